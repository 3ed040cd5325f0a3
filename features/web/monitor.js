// The live critic's operator monitor: one panel per session of `vf serve`, fed by the server's
// snapshots on the websocket /monitor/ws (features/serve.py; docs/serving.md). Plain JavaScript
// and <canvas>, no third-party code and no build step.
"use strict";

(() => {
  const RECONNECT_MS = 2000;
  // The key: ?token=KEY (percent-decoded, a '+' kept: URLSearchParams would make it a space),
  // else what the server put in the page for a page let in by the Authorization header.
  const queryToken = () => {
    let found = null;
    for (const part of location.search.replace(/^\?/, "").split("&")) {
      const at = part.indexOf("=");
      if (at > 0 && part.slice(0, at) === "token") {
        try { found = decodeURIComponent(part.slice(at + 1)); } catch { found = null; }
      }
    }
    return found;
  };
  const token = queryToken() ?? document.querySelector('meta[name="vf-token"]')?.content ?? null;
  const wsUrl =
    `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/monitor/ws` +
    (token ? `?token=${encodeURIComponent(token)}` : "");
  const css = getComputedStyle(document.documentElement);
  const color = (name) => css.getPropertyValue(name).trim();

  const sessions = new Map(); // id -> {el, points, thumbs, info}
  let server = null;
  let fields = {}; // point field -> index
  let windowS = 60;
  const state = { snapshots: 0, connected: false };

  const $ = (id) => document.getElementById(id);
  const el = (tag, attrs = {}, ...children) => {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (k === "class") e.className = v;
      else e.setAttribute(k, v);
    }
    e.append(...children);
    return e;
  };

  function panelFor(id) {
    let s = sessions.get(id);
    if (s) return s;
    const stat = (name, label) =>
      el("span", { class: name }, `${label} `, el("b", { "data-stat": name }, "–"));
    const root = el(
      "section",
      { class: "panel", "data-session": String(id), "data-ticks": "0", "data-alert": "false",
        "data-closed": "false", "data-points": "0" },
      el("div", { class: "top" },
        el("h2", {}, `session ${id}`),
        el("span", { class: "peer" }),
        el("span", { class: "state" }),
        el("span", { class: "badge", hidden: "" }, "VALUE ALERT")),
      el("div", { class: "body" },
        el("div", { class: "thumbs" }),
        el("div", { class: "chart" }, el("canvas", { width: "600", height: "190" }))),
      el("div", { class: "stats" },
        stat("ticks", "ticks"), stat("vmc", "V_mc"), stat("pfail", "p_fail"),
        stat("latency", "latency ms"), stat("latency-max", "max"),
        stat("late", "late since connect"), stat("missed", "missed since connect"),
        stat("errors", "errors since connect")),
    );
    $("sessions").append(root);
    s = { el: root, points: [], thumbs: {}, info: null };
    sessions.set(id, s);
    return s;
  }

  // Numbers as the page shows them: a value that is not finite (null, NaN) is a dash.
  const fmt = (v, digits) => (Number.isFinite(v) ? v.toFixed(digits) : "–");

  const fmtSig = (v) => (Number.isFinite(v) ? String(Number(v.toPrecision(4))) : "–");

  function setStat(s, name, text) {
    s.el.querySelector(`[data-stat="${name}"]`).textContent = text;
  }

  function update(entry, now) {
    const s = panelFor(entry.id);
    s.info = entry;
    s.points = entry.full ? entry.points : s.points.concat(entry.points);
    const oldest = now - windowS;
    const W = fields.wall;
    let cut = 0;
    while (cut < s.points.length && s.points[cut][W] < oldest) cut++;
    if (cut) s.points = s.points.slice(cut);
    const last = s.points.length ? s.points[s.points.length - 1] : null;
    const d = s.el.dataset;
    d.ticks = String(entry.ticks);
    d.alert = String(Boolean(entry.alert));
    d.closed = String(entry.closed !== null);
    d.points = String(s.points.length);
    d.late = String(entry.late);
    d.missed = String(entry.missed);
    if (last) {
      d.lastPfail = String(last[fields.p_fail]);
      d.lastVmc = String(last[fields.v_mc]);
      d.lastLatencyMs = String(last[fields.latency_ms]);
    }
    s.el.querySelector(".badge").hidden = !entry.alert;
    s.el.querySelector(".peer").textContent = entry.peer;
    s.el.querySelector(".state").textContent =
      entry.closed !== null ? "closed" : last ? `episode tick ${last[fields.tick]}` : "connected, no tick yet";
    setStat(s, "ticks", String(entry.ticks));
    setStat(s, "vmc", last ? fmt(last[fields.v_mc], 3) : "–");
    setStat(s, "pfail", last ? fmt(last[fields.p_fail], 3) : "–");
    setStat(s, "latency", last ? fmt(last[fields.latency_ms], 1) : "–");
    const latencies = s.points.map((p) => p[fields.latency_ms]).filter(Number.isFinite);
    setStat(s, "latency-max", latencies.length ? fmt(Math.max(...latencies), 1) : "–");
    setStat(s, "late", String(entry.late));
    s.el.querySelector(".late").dataset.nonzero = String(entry.late > 0);
    setStat(s, "missed", String(entry.missed));
    setStat(s, "errors", String(entry.errors));
    if (entry.thumbs) showThumbs(s, entry.thumbs);
    draw(s, now);
  }

  function showThumbs(s, thumbs) {
    const box = s.el.querySelector(".thumbs");
    for (const [camera, url] of Object.entries(thumbs)) {
      let img = box.querySelector(`img[data-camera="${CSS.escape(camera)}"]`);
      if (!img) {
        img = el("img", { "data-camera": camera, alt: camera });
        box.append(el("figure", {}, img, el("figcaption", {}, camera)));
      }
      img.src = url;
    }
  }

  function draw(s, now) {
    const canvas = s.el.querySelector("canvas");
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(100, canvas.clientWidth), h = Math.max(60, canvas.clientHeight);
    if (canvas.width !== Math.round(w * dpr)) canvas.width = Math.round(w * dpr);
    if (canvas.height !== Math.round(h * dpr)) canvas.height = Math.round(h * dpr);
    const g = canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    const L = 34, R = 8, T = 8, B = 20;
    const P = s.points, W = fields.wall;
    const stride = server ? server.stride_s : 0.5;
    // The last minute; a session younger than that is drawn over its own age (20 s at least).
    const age = P.length ? now - P[0][W] + stride : 0;
    const span = Math.min(windowS, Math.max(20, 10 * Math.ceil(age / 10)));
    const x = (wall) => L + ((wall - (now - span)) / span) * (w - L - R);
    const y = (v) => T + (1 - v) * (h - T - B);
    g.font = "10px system-ui, sans-serif";
    g.fillStyle = color("--muted");
    g.strokeStyle = "#2a343e";
    g.lineWidth = 1;
    for (const v of [0, 0.25, 0.5, 0.75, 1]) {
      g.beginPath(); g.moveTo(L, y(v)); g.lineTo(w - R, y(v)); g.stroke();
      g.fillText(v.toFixed(2), 4, y(v) + 3);
    }
    const every = span > 30 ? 10 : 5;
    for (let k = 0; k <= span; k += every) {
      g.fillText(k === 0 ? "now" : `-${k}s`, x(now - k) - (k === 0 ? 18 : 10), h - 6);
    }
    g.save();
    g.beginPath(); g.rect(L, T, w - L - R, h - T - B); g.clip();
    // The server's alert: shaded from each alerted tick to the next (or a stride on).
    g.fillStyle = "rgba(224, 49, 49, 0.25)";
    for (let i = 0; i < P.length; i++) {
      if (!P[i][fields.alert]) continue;
      const x0 = x(P[i][W]);
      const x1 = i + 1 < P.length ? x(P[i + 1][W]) : Math.min(x(P[i][W] + stride), x(now));
      g.fillRect(x0, T, Math.max(1, x1 - x0), h - T - B);
    }
    // Episode starts.
    g.strokeStyle = color("--muted");
    g.setLineDash([2, 3]);
    for (const p of P) {
      if (!p[fields.fresh]) continue;
      g.beginPath(); g.moveTo(x(p[W]), T); g.lineTo(x(p[W]), h - B); g.stroke();
    }
    if (server && Number.isFinite(server.threshold)) {
      g.strokeStyle = color("--threshold");
      g.setLineDash([6, 4]);
      g.lineWidth = 1.5;
      g.beginPath(); g.moveTo(L, y(server.threshold)); g.lineTo(w - R, y(server.threshold)); g.stroke();
    }
    g.setLineDash([]);
    const line = (field, name) => {
      g.strokeStyle = color(name);
      g.lineWidth = 2;
      g.beginPath();
      let gap = true;
      for (const p of P) {
        // A new episode starts a new curve; a value that is not finite breaks it.
        if (!Number.isFinite(p[field]) || !Number.isFinite(p[W])) { gap = true; continue; }
        if (gap || p[fields.fresh]) g.moveTo(x(p[W]), y(p[field]));
        else g.lineTo(x(p[W]), y(p[field]));
        gap = false;
      }
      g.stroke();
      const p = P[P.length - 1];
      if (p && Number.isFinite(p[field]) && Number.isFinite(p[W])) {
        g.fillStyle = color(name);
        g.beginPath(); g.arc(x(p[W]), y(p[field]), 2.5, 0, 2 * Math.PI); g.fill();
      }
    };
    line(fields.v_mc, "--vmc");
    line(fields.p_fail, "--pfail");
    g.restore();
  }

  function onSnapshot(msg) {
    server = msg.server;
    windowS = msg.window_s;
    fields = Object.fromEntries(msg.fields.map((f, i) => [f, i]));
    const now = msg.now;
    $("server-info").textContent =
      `alert at p_fail ≥ ${fmtSig(server.threshold)} for ${server.sustain} tick(s) in a row ` +
      `(${server.threshold_source}) · stride ${server.stride_s} s · ${server.sessions} session(s) · ` +
      `${server.encoder}`;
    $("rules").textContent =
      `late: ${server.late_rule}; missed: ${server.missed_rule}; counted ${server.counts}`;
    const seen = new Set();
    for (const entry of msg.sessions) {
      seen.add(entry.id);
      update(entry, now);
    }
    for (const [id, s] of sessions) {
      if (!seen.has(id)) {
        s.el.remove();
        sessions.delete(id);
      }
    }
    $("empty").hidden = sessions.size > 0;
    state.snapshots += 1;
  }

  function connect() {
    const ws = new WebSocket(wsUrl);
    const badge = $("connection");
    ws.onopen = () => {
      state.connected = true;
      badge.dataset.state = "open";
      badge.textContent = "live";
    };
    ws.onmessage = (ev) => onSnapshot(JSON.parse(ev.data));
    ws.onclose = (ev) => {
      state.connected = false;
      badge.dataset.state = "closed";
      badge.textContent = ev.code === 1013 ? "too many monitors; retrying" : "disconnected; retrying";
      // The server's view starts over on a new connection.
      for (const s of sessions.values()) s.el.remove();
      sessions.clear();
      setTimeout(connect, RECONNECT_MS);
    };
  }

  // For scripts and tests: what the page holds of a session, by field.
  window.vfMonitor = {
    get snapshots() { return state.snapshots; },
    get connected() { return state.connected; },
    sessions: () => [...sessions.keys()],
    series(id) {
      const s = sessions.get(id);
      if (!s) return null;
      return Object.fromEntries(Object.entries(fields).map(([f, i]) => [f, s.points.map((p) => p[i])]));
    },
  };
  connect();
})();
