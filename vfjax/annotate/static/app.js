// vf annotate: the page. Plain JavaScript, no build step, no third-party code.
// The server (vfjax/annotate/server.py) serves the datasets' own videos and writes the tables;
// every change is POSTed at once and the reply says whether the validator accepted it.
"use strict";

const $ = (sel) => document.querySelector(sel);
const S = {
  datasets: [],
  severityKeys: {},
  episodes: [], // summaries from /api/episodes
  cur: null, // the episode shown: /api/episode/d/e
  state: null, // its annotation as edited here
  base: null, // the tables' version this edit is based on (the save precondition)
  stale: null, // a kept draft made on an older version of the tables: edits wait for a choice
  pendingStart: null,
  pendingFrame: null,
  selected: -1,
  saving: false,
  saveCount: 0, // saves answered (or failed): the tests wait on it
  dirty: false,
  conflict: false,
  retry: null,
  matchTimer: null,
  reasonTimer: null,
};

// Drafts: every edit not yet accepted by the server is kept in localStorage (per server, as
// localStorage is per origin), by dataset directory and episode, with the version of the tables
// it was made on: {base, state, refused}. A draft survives a closed tab or a dead server; it is
// removed once the server has saved it.
function draftKey(d, e) { return `vf-annotate:${S.datasets[d].root}:${e}`; }
function getDraft(d, e) {
  try { const x = localStorage.getItem(draftKey(d, e)); return x ? JSON.parse(x) : null; } catch { return null; }
}
function putDraft(d, e, draft) {
  try { localStorage.setItem(draftKey(d, e), JSON.stringify(draft)); } catch { /* full or disabled: the tab keeps it */ }
}
function dropDraft(d, e) { try { localStorage.removeItem(draftKey(d, e)); } catch { /* ignore */ } }
function keepDraft() { if (S.cur) putDraft(S.cur.d, S.cur.episode, { base: S.base, state: S.state, refused: false }); }
function draftsOf(d) {
  const prefix = `vf-annotate:${S.datasets[d].root}:`, out = [];
  try {
    for (let i = 0; i < localStorage.length; i++) {
      const k = localStorage.key(i);
      if (k && k.startsWith(prefix) && /^\d+$/.test(k.slice(prefix.length))) out.push(Number(k.slice(prefix.length)));
    }
  } catch { /* ignore */ }
  return out;
}
// our own save of dataset d took its tables from version `from` to `to`: what else was based on
// `from` (the episode shown, drafts of its other episodes) is based on `to` now
function rebase(d, e, from, to) {
  if (S.cur && S.cur.d === d && S.base === from) S.base = to;
  for (const other of draftsOf(d)) {
    if (other === e) continue;
    const dr = getDraft(d, other);
    if (dr && dr.base === from) { dr.base = to; putDraft(d, other, dr); }
  }
}
function marks(st) {
  return JSON.stringify([st.outcome, st.t_fail ?? null, (st.reason || "").trim(), st.stages_done ?? "",
    (st.intervals || []).map((i) => [i.start ?? null, i.end ?? null, i.severity ?? 0])]);
}
function fmt(x, n = 3) { return typeof x === "number" ? x.toFixed(n).replace(/\.?0+$/, "") || "0" : (x ?? ""); }
function num(x) { return typeof x === "number" && isFinite(x); }

async function getJSON(url) {
  const r = await fetch(url, { credentials: "same-origin" });
  if (!r.ok) throw new Error(`${url}: ${r.status} ${await r.text()}`);
  return r.json();
}

// ------------------------------------------------------------------------- the list

async function loadList() {
  const data = await getJSON("/api/episodes");
  S.episodes = data.episodes;
  showFileProblems(data.file_problems);
  renderList();
}

function showFileProblems(problems) {
  const notes = S.datasets.filter((d) => d.run && d.run.note).map((d) => `${d.name}: --run: ${d.run.note}`);
  const warnings = S.datasets.filter((d) => d.run && d.run.warning).map((d) => `${d.name}: --run: ${d.run.warning}`);
  const lines = [...(problems || []).map((p) => p.text), ...notes, ...[...new Set(warnings)]];
  if (S.draftNote) lines.push(S.draftNote);
  const banner = $("#banner");
  banner.hidden = lines.length === 0;
  banner.textContent = lines.join("\n");
}

function visibleEpisodes() {
  const status = $("#filter-status").value;
  const text = $("#filter-text").value.trim();
  let rows = S.episodes.filter((r) => (!status || r.status === status) && (!text || String(r.episode).startsWith(text)));
  if ($("#sort").value === "disagreement") {
    rows = [...rows].sort((a, b) => (b.disagreement ?? -1) - (a.disagreement ?? -1) || a.d - b.d || a.episode - b.episode);
  }
  return rows;
}

function renderList() {
  const ul = $("#episodes");
  ul.replaceChildren();
  const rows = visibleEpisodes();
  const many = S.datasets.length > 1;
  for (const r of rows) {
    const li = document.createElement("li");
    li.className = r.status.replace(" ", "-");
    if (S.cur && S.cur.d === r.d && S.cur.episode === r.episode) li.classList.add("current");
    li.dataset.d = r.d;
    li.dataset.episode = r.episode;
    li.dataset.status = r.status;
    const outcome = ["success", "failure"].includes(r.outcome) ? r.outcome : (r.recorded_outcome ? `dataset: ${r.recorded_outcome}` : "");
    const bits = [r.status, getDraft(r.d, r.episode) ? "unsaved draft" : "", outcome, r.n_intervals ? `${r.n_intervals} interval(s)` : "", r.n_takeovers ? `${r.n_takeovers} takeover(s)` : ""];
    if (r.disagreement !== null && r.disagreement !== undefined) bits.push(`disagreement ${r.disagreement.toFixed(2)}`);
    li.innerHTML = "";
    const title = document.createElement("div");
    title.textContent = `${many ? S.datasets[r.d].name + " · " : ""}episode ${r.episode} (${fmt(r.duration_s, 1)} s)`;
    const sub = document.createElement("div");
    sub.className = "sub";
    sub.textContent = bits.filter(Boolean).join(" · ");
    li.append(title, sub);
    li.addEventListener("click", () => openEpisode(r.d, r.episode));
    ul.append(li);
  }
  $("#list-count").textContent = `${rows.length} of ${S.episodes.length} episodes`;
}

function neighbour(step) {
  const rows = visibleEpisodes();
  if (!rows.length) return;
  let i = S.cur ? rows.findIndex((r) => r.d === S.cur.d && r.episode === S.cur.episode) : -1;
  i = i < 0 ? 0 : Math.min(rows.length - 1, Math.max(0, i + step));
  openEpisode(rows[i].d, rows[i].episode);
}

// ---------------------------------------------------------------------- an episode

async function openEpisode(d, e) {
  if (S.cur && (S.dirty || S.saving)) await flush();
  clearTimeout(S.reasonTimer);
  const detail = await getJSON(`/api/episode/${d}/${e}`);
  S.cur = detail;
  S.base = detail.version;
  S.conflict = false;
  S.stale = null;
  S.dirty = false;
  let draft = getDraft(d, e), note = null, resend = false;
  if (draft && marks(draft.state) === marks(detail.state)) { dropDraft(d, e); draft = null; }
  if (draft && draft.base === detail.version) {
    S.state = draft.state; // the tables are as the draft found them: carry on from it
    if (draft.refused) note = "This episode has marks the server refused (shown here, not saved).";
    else { note = "Restored marks of this episode that were not saved yet (kept in this browser); saving them now."; resend = true; }
  } else if (draft) {
    S.state = structuredClone(detail.state); // the tables changed since: show them, keep the draft
    S.stale = draft;
  } else S.state = structuredClone(detail.state);
  S.pendingStart = null;
  S.selected = S.state.intervals.length ? 0 : -1;
  setupVideos(detail);
  renderMarks();
  renderProblems(detail.problems, note);
  if (S.stale) showStale();
  showFileProblems(detail.file_problems);
  renderList();
  updateStage();
  S.restored = resend;
  if (resend) { S.dirty = true; save(); }
  const li = document.querySelector(`#episodes li[data-d="${d}"][data-episode="${e}"]`);
  if (li) li.scrollIntoView({ block: "nearest" });
}

// --------------------------------------------------------------------- the videos

function videos() { return [...document.querySelectorAll("#videos video")]; }

function setupVideos(detail) {
  const box = $("#videos");
  for (const v of videos()) { v.pause(); v.removeAttribute("src"); v.load(); }
  box.replaceChildren();
  for (const cam of detail.videos) {
    const fig = document.createElement("figure");
    const v = document.createElement("video");
    v.muted = true;
    v.preload = "auto";
    v.playsInline = true;
    v.dataset.from = cam.from_s;
    v.dataset.camera = cam.camera;
    v.src = cam.url;
    v.playbackRate = Number($("#speed").value);
    v.addEventListener("loadedmetadata", () => { if (v === videos()[0]) seekFrame(frameNow()); else follow(); }, { once: true });
    v.addEventListener("error", () => setStatus("offline", `video ${cam.camera} cannot be played`));
    const cap = document.createElement("figcaption");
    cap.textContent = cam.camera + (cam.from_s ? ` (from ${fmt(cam.from_s)} s in its file)` : "");
    fig.append(v, cap);
    box.append(fig);
  }
  S.frame = 0;
  if (!detail.videos.length) $("#frame-readout").textContent = "this episode has no video";
}

function fps() { return S.cur ? S.cur.fps : 30; }
function lastFrame() { return S.cur ? S.cur.length - 1 : 0; }

function frameNow() {
  const m = videos()[0];
  if (!m || !S.cur) return S.frame || 0;
  if (m.seeking || m.paused) return S.frame || 0;
  const t = m.currentTime - Number(m.dataset.from);
  return Math.max(0, Math.min(lastFrame(), Math.floor(t * fps() + 1e-3)));
}

function timeOf(frame) { return frame / fps(); }

function seekFrame(k) {
  k = Math.max(0, Math.min(lastFrame(), Math.round(k)));
  S.frame = k;
  for (const v of videos()) {
    if (!v.paused) v.pause();
    // the middle of the frame's display interval: the decoder shows frame k, not k - 1
    v.currentTime = Number(v.dataset.from) + (k + 0.5) / fps();
  }
  drawReadout();
  drawTimeline();
}

function togglePlay() {
  const vs = videos();
  if (!vs.length) return;
  if (vs[0].paused) {
    if (S.frame >= lastFrame()) seekFrame(0);
    for (const v of vs) v.play().catch(() => {});
    $("#play").textContent = "pause";
  } else {
    const k = frameNow();
    for (const v of vs) v.pause();
    seekFrame(k);
    $("#play").textContent = "play";
  }
}

function follow() {
  const [m, ...rest] = videos();
  if (!m) return;
  const t = m.currentTime - Number(m.dataset.from);
  for (const v of rest) {
    const want = Number(v.dataset.from) + t;
    if (Math.abs(v.currentTime - want) > 0.5 / fps()) v.currentTime = want; // drift over half a frame
    if (m.paused !== v.paused) { if (m.paused) v.pause(); else v.play().catch(() => {}); }
  }
}

function tick() {
  const m = videos()[0];
  if (m && S.cur && !m.paused) {
    S.frame = frameNow();
    if (m.currentTime - Number(m.dataset.from) >= S.cur.length / fps() - 0.5 / fps()) {
      for (const v of videos()) v.pause();
      seekFrame(lastFrame()); // the end of this episode, not the next one's frames (v3.0)
      $("#play").textContent = "play";
    } else {
      follow();
      drawReadout();
      drawTimeline();
    }
  }
  requestAnimationFrame(tick);
}

function drawReadout() {
  const r = $("#frame-readout");
  const k = S.frame || 0;
  r.dataset.frame = k;
  r.dataset.time = timeOf(k);
  r.textContent = `frame ${k} / ${lastFrame()} · t = ${timeOf(k).toFixed(3)} s`;
}

function setSpeed(step) {
  const sel = $("#speed");
  sel.selectedIndex = Math.max(0, Math.min(sel.options.length - 1, sel.selectedIndex + step));
  for (const v of videos()) v.playbackRate = Number(sel.value);
}

// -------------------------------------------------------------------- the timeline

function drawTimeline() {
  const c = $("#timeline");
  const w = c.clientWidth || 600;
  if (c.width !== w) c.width = w;
  const h = c.height;
  const g = c.getContext("2d");
  g.clearRect(0, 0, w, h);
  if (!S.cur) return;
  const dur = S.cur.duration_s;
  const x = (t) => 4 + (w - 8) * (t / dur);
  g.fillStyle = "#fafbfc";
  g.fillRect(0, 0, w, h);
  // takeover segments: a band on top
  g.fillStyle = "#3d7fd6";
  for (const [a, b] of S.cur.takeovers) g.fillRect(x(a), 2, Math.max(2, x(b) - x(a)), 12);
  g.fillStyle = "#556";
  g.font = "10px system-ui";
  if (S.cur.takeovers.length) g.fillText("takeover", 6, 25);
  // mistake intervals
  S.state.intervals.forEach((iv, j) => {
    if (!num(iv.start) || !num(iv.end)) return;
    const sev = num(iv.severity) ? iv.severity : 0;
    g.fillStyle = `rgba(214, 69, 65, ${0.2 + 0.6 * sev})`;
    g.fillRect(x(iv.start), 30, Math.max(2, x(iv.end) - x(iv.start)), 90);
    if (j === S.selected) { g.strokeStyle = "#8b1d1a"; g.lineWidth = 2; g.strokeRect(x(iv.start), 30, x(iv.end) - x(iv.start), 90); }
    g.fillStyle = "#8b1d1a";
    g.fillText(`${j + 1}`, x(iv.start) + 3, 42);
  });
  if (S.pendingStart !== null) {
    g.setLineDash([4, 3]); g.strokeStyle = "#d64541"; g.lineWidth = 1.5;
    g.beginPath(); g.moveTo(x(S.pendingStart), 28); g.lineTo(x(S.pendingStart), 122); g.stroke();
    g.setLineDash([]);
  }
  // the critic
  const cr = S.cur.critic;
  if (cr && cr.t) {
    const y = (v) => 120 - 88 * Math.max(0, Math.min(1, v));
    const line = (vals, color) => {
      g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath();
      cr.t.forEach((t, i) => (i ? g.lineTo(x(t), y(vals[i])) : g.moveTo(x(t), y(vals[i]))));
      g.stroke();
    };
    line(cr.v_mc, "#2f9e44");
    line(cr.p_fail, "#f08c00");
    if (num(cr.threshold)) {
      g.setLineDash([2, 3]); g.strokeStyle = "#c92a2a"; g.lineWidth = 1;
      g.beginPath(); g.moveTo(x(0), y(cr.threshold)); g.lineTo(x(dur), y(cr.threshold)); g.stroke();
      g.setLineDash([]);
    }
    if (num(cr.onset)) {
      g.setLineDash([5, 3]); g.strokeStyle = "#e08a00"; g.lineWidth = 2;
      g.beginPath(); g.moveTo(x(cr.onset), 16); g.lineTo(x(cr.onset), 124); g.stroke(); g.setLineDash([]);
    }
  }
  if (num(S.state.t_fail)) {
    g.strokeStyle = "#a00"; g.lineWidth = 2.5;
    g.beginPath(); g.moveTo(x(S.state.t_fail), 16); g.lineTo(x(S.state.t_fail), 124); g.stroke();
    g.fillStyle = "#a00"; g.fillText("t_fail", x(S.state.t_fail) + 3, 134);
  }
  // time axis and the playhead
  g.fillStyle = "#556";
  const step = dur > 60 ? 10 : dur > 20 ? 5 : 1;
  for (let t = 0; t <= dur + 1e-9; t += step) { g.fillRect(x(t), 124, 1, 4); g.fillText(`${t}`, x(t) + 2, 146); }
  const ph = x(timeOf(S.frame || 0));
  g.fillStyle = "#111"; g.fillRect(ph - 1, 0, 2, 128);
}

// ------------------------------------------------------------------------- the marks

function renderMarks() {
  const st = S.state, cur = S.cur;
  $("#ep-title").textContent = `${S.datasets.length > 1 ? S.datasets[cur.d].name + " · " : ""}${cur.episode}`;
  const status = $("#ep-status");
  status.textContent = cur.status;
  status.className = `status ${cur.status.replace(" ", "-")}`;
  const meta = [`${cur.length} frames at ${fmt(cur.fps)} fps, ${fmt(cur.duration_s)} s`];
  if (cur.recorded_outcome) meta.push(`the dataset records ${cur.recorded_outcome}`);
  if (cur.takeovers.length) meta.push(`${cur.takeovers.length} takeover segment(s)`);
  $("#ep-meta").textContent = meta.join(" · ");
  for (const o of ["unknown", "success", "failure"]) $(`#outcome-${o}`).checked = st.outcome === o;
  if (document.activeElement !== $("#t-fail")) $("#t-fail").value = num(st.t_fail) ? fmt(st.t_fail, 6) : (st.t_fail ?? "");
  if (document.activeElement !== $("#reason")) $("#reason").value = st.reason || "";
  if (document.activeElement !== $("#stages-done")) $("#stages-done").value = st.stages_done ?? "";
  const ds = S.datasets[cur.d];
  $("#stages-vocab").innerHTML = "";
  const vocab = document.createElement("span");
  vocab.textContent = `task ${ds.task.name}, stages in order: `;
  $("#stages-vocab").append(vocab);
  ds.task.stages.forEach((s, i) => {
    const b = document.createElement("b");
    b.textContent = `${i} ${s}`;
    $("#stages-vocab").append(b, document.createTextNode(i + 1 < ds.task.stages.length ? " → " : ""));
  });
  const cr = cur.critic;
  const sug = $("#suggestion");
  const note = $("#critic-note");
  note.textContent = cr && cr.note ? cr.note : "";
  if (cr && cr.t && !num(cr.threshold)) {
    sug.textContent = `no suggested onset: ${cr.warning || "the run records no alert threshold"}`;
  } else if (cr && cr.t) {
    sug.textContent = num(cr.onset)
      ? `critic's onset: ${fmt(cr.onset)} s (p_fail ≥ ${fmt(cr.threshold)} for ${cr.sustain} sample(s)): g goes there, a accepts it`
      : `the critic never alerts in this episode (threshold ${fmt(cr.threshold)})`;
  } else sug.textContent = "";
  $("#pending").textContent = S.pendingStart !== null ? `interval starts at ${fmt(S.pendingStart)} s: ] ends it after the frame shown` : "";
  const body = $("#intervals tbody");
  body.replaceChildren();
  st.intervals.forEach((iv, j) => {
    const tr = document.createElement("tr");
    if (j === S.selected) tr.className = "selected";
    const cell = (field) => {
      const td = document.createElement("td");
      const inp = document.createElement("input");
      inp.value = num(iv[field]) ? fmt(iv[field], 6) : (iv[field] ?? "");
      inp.dataset.field = field;
      inp.addEventListener("input", () => { S.dirty = true; });
      inp.addEventListener("change", () => { iv[field] = parseCell(inp.value); changed(); });
      td.append(inp);
      return td;
    };
    const n = document.createElement("td");
    n.textContent = j + 1;
    n.addEventListener("click", () => { S.selected = j; renderMarks(); drawTimeline(); seekFrame(Math.round(iv.start * fps())); });
    const del = document.createElement("td");
    const b = document.createElement("button");
    b.type = "button"; b.textContent = "×"; b.title = "remove (delete)";
    b.addEventListener("click", () => { st.intervals.splice(j, 1); S.selected = Math.min(S.selected, st.intervals.length - 1); changed(); });
    del.append(b);
    tr.append(n, cell("start"), cell("end"), cell("severity"), del);
    body.append(tr);
  });
  drawTimeline();
}

function parseCell(text) {
  text = text.trim();
  if (!text) return null;
  const x = Number(text);
  return isFinite(x) ? x : text;
}

function renderProblems(problems, note) {
  const box = $("#problems");
  box.replaceChildren();
  const lines = (problems || []).map((p) => p.text);
  if (!lines.length && !note) return;
  const div = document.createElement("div");
  div.className = "problem";
  div.textContent = [note, ...lines].filter(Boolean).join("\n");
  box.append(div);
}

function setStatus(state, text) {
  const s = $("#save-status");
  s.dataset.state = state;
  s.textContent = text;
}

function updateStage() {
  clearTimeout(S.matchTimer);
  S.matchTimer = setTimeout(async () => {
    if (!S.cur) return;
    const reason = S.state.reason || "";
    const el = $("#stage");
    if (!reason.trim()) { el.textContent = ""; el.dataset.stagesDone = ""; el.className = ""; return; }
    const r = await getJSON(`/api/match/${S.cur.d}?reason=${encodeURIComponent(reason)}`);
    if ((S.state.reason || "") !== reason) return; // typed on since
    if (r.error) { el.className = "bad"; el.textContent = r.error; el.dataset.stagesDone = ""; return; }
    el.className = "";
    el.dataset.stagesDone = r.stages_done;
    el.dataset.stage = r.stage ?? "";
    el.textContent = r.stage !== null
      ? `stage failed: ${r.stage} → stages_done ${r.stages_done}`
      : `stages_done ${r.stages_done} (every stage done)`;
  }, 120);
}

// -------------------------------------------------------------------------- saving

function changed() {
  if (!S.cur) return;
  if (S.stale) { // a kept draft waits for a choice: nothing is edited over it
    S.state = structuredClone(S.cur.state);
    renderMarks();
    setStatus("conflict", "not changed: first keep what is on disk or use the kept draft (see the note)");
    return;
  }
  S.dirty = true;
  keepDraft();
  renderMarks();
  save();
}

function showStale() {
  const dr = S.stale, st = dr.state;
  const what = [`outcome ${st.outcome}`, num(st.t_fail) ? `t_fail ${fmt(st.t_fail)} s` : "", st.reason ? `reason "${st.reason}"` : "",
    `${(st.intervals || []).length} interval(s)`].filter(Boolean).join(", ");
  renderProblems(S.cur.problems, "The tables changed on disk since the marks of this episode kept in this browser " +
    `were made (${what}). Shown: what is on disk now. The kept marks are not saved over it; choose:`);
  const box = $("#problems");
  if (!box.firstChild) return;
  const use = document.createElement("button");
  use.type = "button"; use.id = "use-draft"; use.textContent = "use my kept marks (save them over the disk's)";
  use.addEventListener("click", () => {
    const state = S.stale.state;
    S.stale = null;
    S.state = state;
    S.base = S.cur.version;
    renderProblems(S.cur.problems);
    changed();
  });
  const drop = document.createElement("button");
  drop.type = "button"; drop.id = "discard-draft"; drop.textContent = "keep the disk's, discard mine";
  drop.addEventListener("click", () => {
    dropDraft(S.cur.d, S.cur.episode);
    S.stale = null;
    renderProblems(S.cur.problems);
    renderList();
    setStatus("idle", "kept marks discarded");
  });
  box.firstChild.append(document.createElement("br"), use, " ", drop);
}

async function save() {
  if (S.saving || S.conflict || S.stale || !S.cur) return;
  S.saving = true;
  S.dirty = false;
  clearTimeout(S.retry);
  const cur = S.cur, base = S.base;
  const state = structuredClone(S.state);
  const sent = marks(state);
  setStatus("saving", "saving…");
  let reply, status;
  try {
    const r = await fetch(`/api/episode/${cur.d}/${cur.episode}`, {
      method: "POST",
      credentials: "same-origin",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ version: base, state }),
    });
    status = r.status;
    const text = await r.text();
    try { reply = JSON.parse(text); } catch { reply = { error: `the server answered ${status}: ${text.slice(0, 300)}` }; }
  } catch (err) {
    S.saving = false;
    if (S.cur === cur) S.dirty = true;
    S.saveCount++;
    setStatus("offline", "not saved: the server does not answer (the marks are kept in this browser and saved once it is back)");
    S.retry = setTimeout(() => { if (S.cur === cur && !S.saving) save(); }, 2000);
    return;
  }
  S.saving = false;
  S.saveCount++;
  const same = S.cur === cur;
  const draft = getDraft(cur.d, cur.episode);
  const mine = draft && draft.base === base && marks(draft.state) === sent;
  if (status === 200) {
    rebase(cur.d, cur.episode, base, reply.version);
    if (mine) dropDraft(cur.d, cur.episode);
    else if (draft && draft.base === base) { draft.base = reply.version; putDraft(cur.d, cur.episode, draft); }
    if (same) {
      cur.version = reply.version;
      cur.state = reply.state;
      cur.status = reply.status;
      cur.problems = [];
      if (!S.dirty) {
        const sel = S.selected;
        S.state = structuredClone(reply.state); // as written (times floored to the microsecond)
        S.selected = Math.min(sel, S.state.intervals.length - 1);
      }
    }
    const i = S.episodes.findIndex((r) => r.d === cur.d && r.episode === cur.episode);
    if (i >= 0) S.episodes[i] = reply.summary;
    setStatus("saved", `saved ${new Date().toLocaleTimeString()}` + (reply.written.length ? ` (${reply.written.join(", ")})` : " (no change)"));
    if (same) {
      renderProblems([], S.restored && !S.dirty ? "The marks restored from this browser are saved." : null);
      if (!S.dirty) S.restored = false;
      renderMarks();
    }
    renderList();
  } else if (status === 409) {
    if (!same) { setStatus("conflict", `episode ${cur.episode} not saved: the tables changed on disk (its marks are kept)`); return; }
    S.conflict = true;
    setStatus("conflict", "not saved: the tables changed on disk");
    const box = $("#problems");
    renderProblems([{ text: reply.error }]);
    const b = document.createElement("button");
    b.type = "button"; b.id = "reload"; b.textContent = "reload the episode from disk";
    b.addEventListener("click", async () => {
      S.conflict = false;
      await loadList();
      await openEpisode(cur.d, cur.episode);
    });
    box.firstChild.append(document.createElement("br"), b);
  } else if (status === 400 || status === 422) {
    if (mine) { draft.refused = true; putDraft(cur.d, cur.episode, draft); }
    setStatus("refused", `not saved: ${reply.error}`);
    if (same) renderProblems(reply.problems || [{ text: reply.error }]);
  } else { // the server could not write (500): said, not retried; the marks are kept
    setStatus("error", `not saved: ${reply.error || status}`);
    if (same) renderProblems([{ text: reply.error || `the server answered ${status}` }]);
    return;
  }
  if (same && S.dirty && !S.conflict) save();
}

async function flush() {
  // at most 2.5 s: what is not saved by then stays a draft (saved when the episode is opened)
  for (let i = 0; i < 50 && (S.saving || S.dirty) && !S.conflict && !S.stale; i++) {
    if (!S.saving) save();
    await new Promise((r) => setTimeout(r, 50));
  }
}

// ------------------------------------------------------------------------- editing

function now() { return timeOf(S.frame || 0); }

function setOutcome(o) { S.state.outcome = o; changed(); }

function markFail() {
  S.state.t_fail = now();
  if (S.state.outcome !== "failure") S.state.outcome = "failure";
  changed();
}

function startInterval() { S.pendingStart = now(); S.pendingFrame = S.frame || 0; renderMarks(); }

// [ marks the start of its frame, ] the end of the frame shown (the next frame's time): the
// interval holds both frames, and [ ] on one frame makes a one-frame interval
function endInterval() {
  if (S.pendingStart === null) { setStatus(S.dirty ? "saving" : "idle", "press [ first to start an interval"); return; }
  let ka = S.pendingFrame, kb = S.frame || 0;
  if (kb < ka) [ka, kb] = [kb, ka];
  const a = timeOf(ka), b = timeOf(kb + 1);
  S.pendingStart = null;
  const ivs = S.state.intervals;
  let at = ivs.findIndex((iv) => num(iv.start) && iv.start > a);
  if (at < 0) at = ivs.length;
  ivs.splice(at, 0, { start: a, end: b, severity: 0 });
  S.selected = at;
  changed();
}

function setSeverity(k) {
  if (S.selected < 0 || !S.state.intervals[S.selected]) return;
  S.state.intervals[S.selected].severity = S.severityKeys[k];
  changed();
}

function onKey(ev) {
  const t = ev.target;
  const typing = t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA") && t.type !== "radio";
  if (ev.key === "Escape") {
    if (!$("#help").hidden) { $("#help").hidden = true; return; }
    if (typing) { t.blur(); ev.preventDefault(); }
    S.pendingStart = null; renderMarks();
    return;
  }
  if (typing) {
    if (ev.key === "Enter") { t.blur(); ev.preventDefault(); }
    return;
  }
  if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (!S.cur) return;
  const k = ev.key;
  const handled = () => ev.preventDefault();
  switch (k) {
    case " ": togglePlay(); break;
    case "ArrowLeft": seekFrame(frameNow() - (ev.shiftKey ? Math.round(fps()) : 1)); break;
    case "ArrowRight": seekFrame(frameNow() + (ev.shiftKey ? Math.round(fps()) : 1)); break;
    case "j": seekFrame(frameNow() - 5 * Math.round(fps())); break;
    case "l": seekFrame(frameNow() + 5 * Math.round(fps())); break;
    case "Home": seekFrame(0); break;
    case "End": seekFrame(lastFrame()); break;
    case "+": case "=": setSpeed(1); break;
    case "-": setSpeed(-1); break;
    case "s": setOutcome("success"); break;
    case "x": setOutcome("failure"); break;
    case "u": setOutcome("unknown"); break;
    case "f": markFail(); break;
    case "F": S.state.t_fail = null; changed(); break;
    case "t": if (num(S.state.t_fail)) seekFrame(Math.round(S.state.t_fail * fps())); break;
    case "g": if (S.cur.critic && num(S.cur.critic.onset)) seekFrame(Math.round(S.cur.critic.onset * fps())); break;
    case "a":
      if (S.cur.critic && num(S.cur.critic.onset)) {
        seekFrame(Math.round(S.cur.critic.onset * fps()));
        markFail();
      }
      break;
    case "r": $("#reason").focus(); break;
    case "[": startInterval(); break;
    case "]": endInterval(); break;
    case "0": case "1": case "2": case "3": setSeverity(k); break;
    case "i":
      if (S.state.intervals.length) { S.selected = (S.selected + 1) % S.state.intervals.length; renderMarks(); }
      break;
    case "Delete": case "Backspace":
      if (S.selected >= 0) {
        S.state.intervals.splice(S.selected, 1);
        S.selected = Math.min(S.selected, S.state.intervals.length - 1);
        changed();
      }
      break;
    case "n": neighbour(1); break;
    case "p": neighbour(-1); break;
    case "?": $("#help").hidden = !$("#help").hidden; break;
    default: return;
  }
  handled();
}

// --------------------------------------------------------------------------- start

function wire() {
  document.addEventListener("keydown", onKey);
  $("#play").addEventListener("click", togglePlay);
  $("#step-back").addEventListener("click", () => seekFrame(frameNow() - 1));
  $("#step-fwd").addEventListener("click", () => seekFrame(frameNow() + 1));
  $("#speed").addEventListener("change", () => { for (const v of videos()) v.playbackRate = Number($("#speed").value); $("#speed").blur(); });
  $("#help-button").addEventListener("click", () => { $("#help").hidden = !$("#help").hidden; });
  $("#help").addEventListener("click", () => { $("#help").hidden = true; });
  for (const id of ["filter-status", "sort"]) $(`#${id}`).addEventListener("change", () => { renderList(); $(`#${id}`).blur(); });
  $("#filter-text").addEventListener("input", renderList);
  for (const o of ["unknown", "success", "failure"]) {
    $(`#outcome-${o}`).addEventListener("change", () => { setOutcome(o); $(`#outcome-${o}`).blur(); });
  }
  for (const id of ["t-fail", "stages-done"]) $(`#${id}`).addEventListener("input", () => { S.dirty = true; });
  $("#t-fail").addEventListener("change", () => { S.state.t_fail = parseCell($("#t-fail").value); if (num(S.state.t_fail) && S.state.outcome !== "failure") S.state.outcome = "failure"; changed(); });
  $("#clear-tfail").addEventListener("click", () => { S.state.t_fail = null; changed(); });
  $("#stages-done").addEventListener("change", () => { S.state.stages_done = $("#stages-done").value.trim(); changed(); });
  const reason = $("#reason");
  reason.addEventListener("input", () => {
    if (!S.cur || S.stale) return;
    S.state.reason = reason.value;
    S.dirty = true; // a closing tab warns, and the draft is kept
    keepDraft();
    updateStage();
    clearTimeout(S.reasonTimer);
    S.reasonTimer = setTimeout(changed, 400);
  });
  reason.addEventListener("change", () => { clearTimeout(S.reasonTimer); S.state.reason = reason.value; changed(); });
  $("#timeline").addEventListener("click", (ev) => {
    if (!S.cur) return;
    const c = $("#timeline");
    const t = ((ev.offsetX - 4) / (c.clientWidth - 8)) * S.cur.duration_s;
    seekFrame(Math.round(t * fps()));
  });
  window.addEventListener("resize", drawTimeline);
  window.addEventListener("beforeunload", (ev) => { if (S.dirty || S.saving) ev.preventDefault(); });
}

async function start() {
  wire();
  const info = await getJSON("/api/datasets");
  S.datasets = info.datasets;
  S.severityKeys = info.severity_keys;
  if (new URLSearchParams(location.search).has("token")) history.replaceState(null, "", location.pathname); // the cookie holds it
  const kept = S.datasets.flatMap((d) => draftsOf(d.d).map((e) => `${S.datasets.length > 1 ? d.name + " · " : ""}${e}`));
  if (kept.length) S.draftNote = `Marks not saved yet are kept in this browser for episode(s) ${kept.join(", ")}: each is restored (and saved, if the tables have not changed since) when it is opened.`;
  $("#datasets-title").textContent = S.datasets.map((d) => `${d.name} (LeRobot ${d.version}, ${d.n_episodes} episodes, task ${d.task.name}) → ${d.directory}`).join(" · ");
  const withRun = S.datasets.some((d) => d.run && !d.run.note);
  $("#sort").disabled = !withRun;
  if (withRun) $("#sort").value = "disagreement";
  await loadList();
  requestAnimationFrame(tick);
  const first = visibleEpisodes()[0];
  if (first) await openEpisode(first.d, first.episode);
  document.body.dataset.ready = "1";
}

start().catch((err) => { setStatus("offline", String(err)); });
