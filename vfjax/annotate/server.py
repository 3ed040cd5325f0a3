"""The `vf annotate` web application (aiohttp): the page, the datasets' videos, the tables.

Routes (every one behind the token check when a token is set):

    GET  /                              the page (static/index.html)
    GET  /static/{name}                 the page's script and style sheet (a fixed list)
    GET  /api/datasets                  the datasets, their cameras, task and the run's note
    GET  /api/episodes                  every episode's status (and the critic's disagreement)
    GET  /api/episode/{d}/{e}           one episode: its annotation, problems, videos, takeover
                                        segments, the critic's curves and suggested onset
    POST /api/episode/{d}/{e}           save its annotation: {"version": ..., "state": {...}}
    GET  /api/match/{d}?reason=TEXT     the stage the project's matcher reads from a reason
    GET  /video/{d}/{e}/{c}             camera c's video file of episode e (HTTP ranges)

A video is found by (dataset, episode, camera) in the dataset's metadata, never by a path from
the request, and is served only when it lies inside the dataset's directory.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import numpy as np
from aiohttp import web

from vfjax.annotate import tables as T
from vfjax.formats.annotations import (
    EpisodeInfo,
    check_tables,
    takeover_segments,
)
from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import (
    EpisodeRef,
    LocalDataset,
    open_dataset,
    read_frame_table,
    read_lerobot_episodes,
)
from vfjax.formats.stages import StageMatchError, TaskStages

STATIC = Path(__file__).with_name("static")
# The files of the page, by the name the page asks for: nothing else under static/ is served.
STATIC_FILES = {
    "app.js": "text/javascript",
    "app.css": "text/css",
    "index.html": "text/html",
}
# The token's cookie is named by the server's port: cookies are not kept apart by port, so two
# servers on one host would otherwise overwrite each other's.
TOKEN_COOKIE = "vf_annotate_token_{port}"
# `vf eval`'s default `--sustain` (vfjax/eval_run.py), for a metrics.json that does not record it.
DEFAULT_SUSTAIN = 2
# Severity levels the keys 1, 2 and 3 set (0 sets none: the interval does not dip V_mc).
SEVERITY_KEYS = {"0": 0.0, "1": 0.3, "2": 0.6, "3": 1.0}


class AnnotateError(VfError):
    """A dataset or run `vf annotate` cannot open."""


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address or name (only this machine can connect)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass
class Critic:
    """The critic's per-sample predictions of one dataset's episodes (`vf eval`'s file)."""

    threshold: float | None  # None: the run records none (no suggested onsets)
    sustain: int
    curves: dict[int, dict[str, np.ndarray]]  # episode -> t, v_mc, p_fail
    warning: str | None = None  # why there are no suggested onsets


@dataclass
class Dataset:
    index: int
    root: Path
    meta: LocalDataset
    episodes: dict[int, EpisodeInfo]
    refs: dict[int, EpisodeRef]
    directory: Path
    task: TaskStages
    takeovers: dict[int, list[tuple[float, float]]]
    critic: Critic | None = None
    critic_note: str | None = None  # why the run has nothing for this dataset
    problems_cache: dict = field(default_factory=dict)

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.meta.video_keys


def open_annotated(index: int, root: Path, task: TaskStages, directory: Path | None) -> Dataset:
    """A dataset as the app shows it: its metadata, episodes, takeover segments."""
    meta = open_dataset(root)
    episodes = read_lerobot_episodes(meta.root)
    takeovers: dict[int, list[tuple[float, float]]] = {}
    if meta.takeover_key is not None:
        frames = read_frame_table(meta.root)  # sorted by (episode_index, frame_index)
        ep = frames["episode_index"]
        cuts = np.flatnonzero(np.diff(ep)) + 1
        starts, stops = np.concatenate([[0], cuts]), np.concatenate([cuts, [len(ep)]])
        for a, b in zip(starts, stops, strict=True):
            e = int(ep[a]) if b > a else None
            info = episodes.get(e)
            if info is None:
                continue
            try:
                segments = takeover_segments(
                    frames["takeover"][a:b], frames["timestamp"][a:b], info.duration_s
                )  # float32 timestamps: shown to the microsecond
            except ValueError as exc:
                raise AnnotateError(
                    f"{meta.root}: episode {e}'s takeover flag cannot be read into segments ({exc})"
                ) from exc
            takeovers[e] = [(round(a, 6), round(b, 6)) for a, b in segments]
    return Dataset(
        index=index,
        root=meta.root,
        meta=meta,
        episodes=episodes,
        refs={r.episode_index: r for r in meta.episodes},
        directory=directory if directory is not None else meta.root / "annotations",
        task=task,
        takeovers=takeovers,
    )


# ------------------------------------------------------------------------------- the run


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise AnnotateError(f"{path}: cannot read ({e})") from e


def _sources_of_store(url: str, what: str) -> tuple[list[dict], str | None]:
    """The datasets a store records (its meta.json "sources"), or why they cannot be read."""
    try:
        from vfjax.formats.store import open_store

        return list(open_store(url).meta.get("sources") or []), None
    except Exception as e:  # an unreadable or moved store, or no tensorstore installed
        return [], f"{what} {url} cannot be opened to read its datasets ({e})"


def _store_sources(run: Path, metrics: dict | None) -> tuple[list[dict], str | None]:
    """The datasets of the store the run's predictions were made on, or [] and why not: the
    store `vf eval --store` evaluated on (metrics.json), else the run's own store (its header as
    RUN/assets.json copied it, or, for an older run whose assets.json holds only its URL, the
    store itself)."""
    assets = _json(run / "assets.json")
    store = (assets or {}).get("store") or {}
    url = store.get("url")
    evaluated = ((metrics or {}).get("source") or {}).get("store")
    if evaluated and url and Path(str(evaluated)).resolve() != Path(str(url)).resolve():
        sources, why = _sources_of_store(str(evaluated), "the store `vf eval --store` read,")
        if why:
            raise AnnotateError(f"{run}: {why}")
        return sources, None
    sources = list((store.get("meta") or {}).get("sources") or [])
    if sources:
        return sources, None
    url = url or evaluated
    if url:
        return _sources_of_store(str(url), "the run's store")
    if assets is None:
        return [], f"{run} has no assets.json (the run's record of its store)"
    return [], f"{run}/assets.json records no store"


def _run_dirs(run: Path, metrics_of) -> tuple[Path, Path]:
    """(the run directory, the directory of its predictions) for `--run RUN`, `--run RUN/eval`
    or `vf eval --out DIR` (whose metrics.json names the run)."""
    from vfjax.formats.predictions import PREDICTIONS_FILE

    if (run / "eval" / PREDICTIONS_FILE).is_file():
        return run, run / "eval"
    if not (run / PREDICTIONS_FILE).is_file():  # no predictions: where they were looked for
        if run.name == "eval" and not (run / "eval").is_dir():
            return run.parent, run
        return run, run / "eval"
    metrics = metrics_of(run) or {}
    named = ((metrics.get("source") or {}).get("run")) or None
    for candidate in (run.parent, Path(named) if named else None):
        if candidate is not None and (candidate / "assets.json").is_file():
            return candidate, run
    return run, run


def attach_run(run: Path, datasets: list[Dataset]) -> list[str]:
    """Read `vf eval`'s predictions of a run (RUN/eval/predictions.parquet, the alert threshold
    and sustain rule of RUN/eval/metrics.json) onto the datasets they cover; returns a warning
    per thing the page cannot show (no alert rule, a dataset the run has no predictions for)."""
    from vfjax.formats.predictions import PREDICTIONS_FILE, read_predictions

    run = Path(run)
    if not run.is_dir():
        raise AnnotateError(f"--run {run}: no such directory")
    run_dir, eval_dir = _run_dirs(run, lambda d: _json(d / "metrics.json"))
    path = eval_dir / PREDICTIONS_FILE
    if not path.is_file():
        raise AnnotateError(
            f"--run {run}: no {PREDICTIONS_FILE} in {eval_dir} (run `vf eval {run_dir}` first: "
            "it writes the critic's per-sample V_mc and p_fail there)"
        )
    notes = []
    metrics = _json(eval_dir / "metrics.json")
    alert = (metrics or {}).get("alert") or {}
    threshold = alert.get("threshold")
    threshold = float(threshold) if isinstance(threshold, int | float) else None
    sustain = alert.get("sustain_samples")
    sustain = int(sustain) if isinstance(sustain, int) and sustain >= 1 else DEFAULT_SUSTAIN
    warning = None
    if metrics is None:
        warning = (
            f"{eval_dir} has no metrics.json (the alert rule `vf eval` writes beside the "
            "predictions): the curves are drawn, but without a threshold there are no "
            "suggested onsets"
        )
    elif threshold is None:
        warning = (
            f"{eval_dir}/metrics.json records no alert threshold (the critic never reached the "
            "target false-positive rate): no suggested onsets"
        )
    if warning:
        notes.append(warning)
    sources, why = _store_sources(run_dir, metrics)
    cols = read_predictions(path, ("dataset", "episode_index", "timestamp", "v_mc", "p_fail"))
    held = sorted({int(x) for x in np.unique(cols["dataset"])})
    for ds in datasets:
        hits = [
            i
            for i, s in enumerate(sources)
            if s.get("root") and Path(s["root"]).resolve() == ds.root.resolve()
        ]
        if not sources and len(held) == 1 and len(datasets) == 1:
            hits = held  # the predictions are of one dataset, and one is open: that one
            notes.append(
                f"{why}; the predictions hold one dataset, taken to be {ds.root} (its episode "
                "indices are matched as they are)"
            )
        if not hits:
            covered = ", ".join(str(s.get("root")) for s in sources) or f"none recorded: {why}"
            ds.critic_note = (
                f"the run's predictions are of other datasets ({covered}), none of them {ds.root}"
            )
            notes.append(f"{ds.root}: {ds.critic_note}")
            continue
        rows = np.isin(cols["dataset"], hits)
        curves: dict[int, dict[str, np.ndarray]] = {}
        for e in np.unique(cols["episode_index"][rows]):
            sel = rows & (cols["episode_index"] == e)
            order = np.argsort(cols["timestamp"][sel], kind="stable")
            curves[int(e)] = {k: cols[k][sel][order] for k in ("timestamp", "v_mc", "p_fail")}
        ds.critic = Critic(threshold, sustain, curves, warning)
        if not curves:
            ds.critic_note = "the run's predictions hold no episode of this dataset"
            notes.append(f"{ds.root}: {ds.critic_note}")
    return notes


def suggested_onset(critic: Critic, curve: dict[str, np.ndarray]) -> float | None:
    """When the critic's alert fires: the first sample at which p_fail >= threshold has held for
    `sustain` samples in a row (the rule `vf eval` measures its leads with and `vf serve` alerts
    by), or None; None too when the run records no threshold."""
    if critic.threshold is None:
        return None
    above = curve["p_fail"] >= critic.threshold
    run = 0
    for i, hit in enumerate(above):
        run = run + 1 if hit else 0
        if run >= critic.sustain:
            return float(curve["timestamp"][i])
    return None


def disagreement(
    critic: Critic | None, curve, outcome: str | None, t_fail, intervals
) -> float | None:
    """How much the critic and the annotation disagree on an episode, in [0, 1] (docs/
    annotations.md), by the outcome annotated or else the one the dataset records: neither,
    the critic's max p_fail (it thinks the episode failed); a
    success, its max p_fail outside the marked mistake intervals (a spike nobody explained); a
    failure, 1 - max p_fail (the critic missed it), or, when both exist, the gap between its
    onset and t_fail over 10 s if larger. None without predictions."""
    if critic is None or curve is None or not len(curve["p_fail"]):
        return None
    t, p = curve["timestamp"], curve["p_fail"]
    if outcome == "failure":
        score = 1.0 - float(p.max())
        onset = suggested_onset(critic, curve)
        if onset is not None and isinstance(t_fail, int | float):
            score = max(score, min(1.0, abs(onset - t_fail) / 10.0))
        return score
    if outcome == "success":
        outside = np.ones(len(t), bool)
        for i in intervals:
            if isinstance(i.get("start"), int | float) and isinstance(i.get("end"), int | float):
                outside &= ~((t >= i["start"]) & (t < i["end"]))
        return float(p[outside].max()) if outside.any() else 0.0
    return float(p.max())


# ------------------------------------------------------------------------------ the state


def _problem_json(p) -> dict:
    return {"file": Path(p.file).name, "line": p.line, "episode": p.episode, "text": str(p)}


def _snapshot(ds: Dataset):
    """The tables as on disk now: (bytes, parsed, version, annotation set, problems). A set of
    tables a killed server left half written is finished first (`tables.recover`)."""
    if T.needs_recovery(ds.directory):
        with T.locked(ds.directory):
            T.recover(ds.directory)
    data = T.read_tables(ds.directory)
    version = T.version(data)
    cached = ds.problems_cache.get("version")
    if cached == version:
        return ds.problems_cache["value"]
    parsed = {name: T.Table.parse(name, data[name]) for name in T.NAMES}
    result, problems = check_tables(ds.directory, data, ds.episodes, ds.task)
    value = (data, parsed, version, result, problems)
    ds.problems_cache.update(version=version, value=value)
    return value


def _status(ds: Dataset, e: int, parsed, problems) -> str:
    if any(p.episode == e for p in problems):
        return "invalid"
    state = T.episode_state(parsed, e)
    if state["outcome"] in ("success", "failure"):
        return "annotated"
    return "not annotated"


def episode_summary(ds: Dataset, e: int, parsed, problems) -> dict:
    state = T.episode_state(parsed, e)
    info = ds.episodes[e]
    outcome = state["outcome"] if state["outcome"] in ("success", "failure") else None
    outcome = outcome or info.outcome
    curve = ds.critic.curves.get(e) if ds.critic is not None else None
    score = disagreement(ds.critic, curve, outcome, state["t_fail"], state["intervals"])
    return {
        "d": ds.index,
        "episode": e,
        "status": _status(ds, e, parsed, problems),
        "outcome": state["outcome"],
        "recorded_outcome": info.outcome,
        "duration_s": info.duration_s,
        "t_fail": state["t_fail"],
        "n_intervals": len(state["intervals"]),
        "n_takeovers": len(ds.takeovers.get(e, [])),
        "disagreement": score,
        "max_p_fail": float(curve["p_fail"].max())
        if curve is not None and len(curve["p_fail"])
        else None,
    }


def episode_detail(ds: Dataset, e: int, request_token: str | None) -> dict:
    _, parsed, version, _, problems = _snapshot(ds)
    info, ref = ds.episodes[e], ds.refs[e]
    query = f"?token={quote(request_token, safe='')}" if request_token else ""
    videos = []
    for c, key in enumerate(ds.cameras):
        seg = ref.videos.get(key)
        if seg is None:
            continue
        videos.append(
            {
                "camera": key,
                "url": f"/video/{ds.index}/{e}/{c}{query}",
                "from_s": seg.start_s,
                "to_s": seg.end_s,
            }
        )
    critic = None
    if ds.critic is not None:
        curve = ds.critic.curves.get(e)
        if curve is None:
            critic = {
                "note": "the run has no predictions for this episode (`vf eval` predicts the "
                "run's validation episodes)"
            }
        else:
            onset = suggested_onset(ds.critic, curve)
            if onset is not None:  # snapped to the frame the page marks
                onset = round(onset * ds.meta.fps) / ds.meta.fps
            critic = {
                "t": curve["timestamp"].tolist(),
                "v_mc": curve["v_mc"].tolist(),
                "p_fail": curve["p_fail"].tolist(),
                "threshold": ds.critic.threshold,
                "sustain": ds.critic.sustain,
                "onset": onset,
                "warning": ds.critic.warning,
            }
    elif ds.critic_note:
        critic = {"note": ds.critic_note}
    file_problems = [_problem_json(p) for p in problems if p.episode is None]
    return {
        "d": ds.index,
        "episode": e,
        "fps": ds.meta.fps,
        "length": ref.length,
        "duration_s": info.duration_s,
        "recorded_outcome": info.outcome,
        "state": T.episode_state(parsed, e),
        "status": _status(ds, e, parsed, problems),
        "problems": [_problem_json(p) for p in problems if p.episode == e],
        "file_problems": file_problems,
        "version": version,
        "videos": videos,
        "takeovers": ds.takeovers.get(e, []),
        "critic": critic,
        "directory": str(ds.directory),
    }


def _judge(ds: Dataset, e: int, body: dict):
    """(status, reply, changed files, snapshot) of an edit against the tables as on disk now."""
    snap = _snapshot(ds)
    data, parsed, version, _, problems = snap
    if body["version"] != version:
        return (
            409,
            {
                "error": f"the annotation tables in {ds.directory} changed on disk since this page "
                "loaded them (another editor or another tab?); nothing was written. Reload the "
                "episode to see what is there now (your marks are kept in this tab), then mark again.",
                "version": version,
            },
            {},
        )
    blocking = [p for p in problems if p.episode is None]
    if blocking:
        return (
            422,
            {
                "error": "the tables have problems no edit can fix; correct the files first",
                "problems": [_problem_json(p) for p in blocking],
            },
            {},
        )
    try:
        changed = T.edited_tables(
            parsed, e, body.get("state"), ds.episodes[e].duration_s, ds.meta.fps
        )
    except T.EditError as exc:
        return 422, {"error": str(exc), "problems": [{"text": str(exc), "episode": e}]}, {}
    candidate = {**data, **changed}
    _, after = check_tables(ds.directory, candidate, ds.episodes, ds.task)
    refused = [p for p in after if p.episode == e or p.episode is None]
    if refused:
        return (
            422,
            {
                "error": "the validator refuses this edit; nothing was written",
                "problems": [_problem_json(p) for p in refused],
            },
            {},
        )
    return 200, None, changed


def save_episode(ds: Dataset, e: int, body: Any) -> tuple[int, dict]:
    """Apply an edit: (HTTP status, reply). 409 when the tables changed since the page loaded
    them, 422 when the validator refuses the result (nothing is written), 500 when the files
    cannot be written (the error named), 200 once written. The check and the write happen
    under the directory's lock (`tables.locked`), so a second server cannot slip in between."""
    if not isinstance(body, dict) or not isinstance(body.get("version"), str):
        return 400, {"error": "the request needs {version, state}"}
    try:
        status, reply, changed = _judge(ds, e, body)  # a refusal needs no lock (nor directory)
        if status == 200 and changed:
            with T.locked(ds.directory):
                status, reply, changed = _judge(ds, e, body)
                if status == 200 and changed:
                    T.write_tables(ds.directory, changed)
        if status != 200:
            return status, reply
        _, parsed, version, _, problems = _snapshot(ds)
    except OSError as exc:
        where = exc.filename or ds.directory
        return 500, {
            "error": f"cannot write the annotation tables in {ds.directory} ({where}: "
            f"{exc.strerror or exc}); nothing was saved, the marks are kept in the page",
        }
    return 200, {
        "version": version,
        "written": sorted(changed),
        "status": _status(ds, e, parsed, problems),
        "state": T.episode_state(parsed, e),
        "summary": episode_summary(ds, e, parsed, problems),
    }


# ------------------------------------------------------------------------------ the app

DATASETS = web.AppKey("datasets", list)
TOKEN = web.AppKey("token", str)
LOCAL = web.AppKey("local", bool)


def _hostname(host: str) -> str:
    """The name or address of a Host header, without its port (`[::1]:8000` -> `::1`)."""
    if host.startswith("["):
        return host[1 : host.find("]")]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def cookie_name(request: web.Request) -> str:
    """The token cookie of the server that answers `request` (by its listening port)."""
    sockname = request.transport.get_extra_info("sockname") if request.transport else None
    port = sockname[1] if isinstance(sockname, tuple) and len(sockname) > 1 else request.url.port
    return TOKEN_COOKIE.format(port=port)


def page_url(url: str, token: str | None) -> str:
    """The URL to open: the server's, with the token quoted into its query."""
    return f"{url}?token={quote(token, safe='')}" if token else url


def _request_token(request: web.Request) -> str | None:
    if "token" in request.query:
        return request.query["token"]
    cookie = request.cookies.get(cookie_name(request))
    return unquote(cookie) if cookie is not None else None


@web.middleware
async def guard(request: web.Request, handler):
    """The token (when set), the Host header of a loopback bind (no DNS rebinding), and JSON
    POSTs from the page's own origin only (no cross-site form posts)."""
    token = request.app[TOKEN]
    if token:
        given = _request_token(request) or ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            return web.json_response(
                {"error": "this server needs its token: open the URL with ?token=TOKEN"},
                status=401,
            )
    elif request.app[LOCAL]:
        if not is_loopback(_hostname(request.host or "")):
            return web.json_response({"error": f"Host {request.host!r} is not local"}, status=403)
    if request.method == "POST":
        if request.content_type != "application/json":
            return web.json_response({"error": "POST needs application/json"}, status=415)
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return web.json_response({"error": f"origin {origin} refused"}, status=403)
    response = await handler(request)
    if token and request.query.get("token") and isinstance(response, web.StreamResponse):
        response.set_cookie(
            cookie_name(request), quote(token, safe=""), httponly=True, samesite="Strict", path="/"
        )
    return response


def _dataset(request: web.Request) -> Dataset:
    datasets = request.app[DATASETS]
    d = int(request.match_info["d"])
    if not 0 <= d < len(datasets):
        raise web.HTTPNotFound(text=f"no dataset {d}")
    return datasets[d]


def _episode(request: web.Request, ds: Dataset) -> int:
    e = int(request.match_info["e"])
    if e not in ds.episodes or e not in ds.refs:
        raise web.HTTPNotFound(text=f"dataset {ds.index} has no episode {e}")
    return e


async def page(request: web.Request) -> web.StreamResponse:
    return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


async def static(request: web.Request) -> web.StreamResponse:
    name = request.match_info["name"]
    if name not in STATIC_FILES:
        raise web.HTTPNotFound()
    return web.FileResponse(
        STATIC / name, headers={"Content-Type": STATIC_FILES[name], "Cache-Control": "no-cache"}
    )


async def favicon(request: web.Request) -> web.StreamResponse:
    return web.Response(status=204)


async def datasets_info(request: web.Request) -> web.Response:
    out = []
    for ds in request.app[DATASETS]:
        out.append(
            {
                "d": ds.index,
                "root": str(ds.root),
                "name": ds.root.name,
                "version": ds.meta.version,
                "fps": ds.meta.fps,
                "cameras": list(ds.cameras),
                "n_episodes": len(ds.episodes),
                "directory": str(ds.directory),
                "task": {"name": ds.task.name, "stages": list(ds.task.stages)},
                "run": None
                if ds.critic is None and ds.critic_note is None
                else {
                    "note": ds.critic_note,
                    "threshold": ds.critic.threshold if ds.critic else None,
                    "warning": ds.critic.warning if ds.critic else None,
                    "sustain": ds.critic.sustain if ds.critic else None,
                    "episodes": len(ds.critic.curves) if ds.critic else 0,
                },
            }
        )
    return web.json_response({"datasets": out, "severity_keys": SEVERITY_KEYS})


async def episodes_list(request: web.Request) -> web.Response:
    rows, file_problems = [], []
    for ds in request.app[DATASETS]:
        _, parsed, _, _, problems = _snapshot(ds)
        file_problems += [_problem_json(p) for p in problems if p.episode is None]
        rows += [episode_summary(ds, e, parsed, problems) for e in sorted(ds.episodes)]
    return web.json_response({"episodes": rows, "file_problems": file_problems})


async def episode_get(request: web.Request) -> web.Response:
    ds = _dataset(request)
    e = _episode(request, ds)
    return web.json_response(episode_detail(ds, e, _request_token(request)))


async def episode_post(request: web.Request) -> web.Response:
    ds = _dataset(request)
    e = _episode(request, ds)
    try:
        body = await request.json()
    except ValueError:
        return web.json_response({"error": "the body is not JSON"}, status=400)
    status, reply = save_episode(ds, e, body)
    return web.json_response(reply, status=status)


async def match(request: web.Request) -> web.Response:
    ds = _dataset(request)
    reason = request.query.get("reason", "")
    if not reason.strip():
        return web.json_response({"stages_done": None, "stage": None, "error": None})
    try:
        k = ds.task.match(reason)
    except StageMatchError as e:
        return web.json_response({"stages_done": None, "stage": None, "error": str(e)})
    stage = ds.task.stages[k] if k < ds.task.n_stages else None
    return web.json_response({"stages_done": k, "stage": stage, "error": None})


async def video(request: web.Request) -> web.StreamResponse:
    ds = _dataset(request)
    e = _episode(request, ds)
    c = int(request.match_info["c"])
    if not 0 <= c < len(ds.cameras) or ds.cameras[c] not in ds.refs[e].videos:
        raise web.HTTPNotFound(text=f"episode {e} has no camera {c}")
    path = ds.refs[e].videos[ds.cameras[c]].path
    root = ds.root.resolve()
    try:
        real = path.resolve(strict=True)
    except OSError:
        raise web.HTTPNotFound(text=f"episode {e}'s video of camera {c} is missing") from None
    if not real.is_relative_to(root) or not real.is_file():
        raise web.HTTPNotFound(text="not a file of the dataset")
    return web.FileResponse(real, headers={"Content-Type": "video/mp4"})


def make_app(datasets: list[Dataset], *, token: str | None = None, local: bool = True):
    app = web.Application(middlewares=[guard], client_max_size=1 << 20)
    app[DATASETS] = datasets
    app[TOKEN] = token or ""
    app[LOCAL] = local
    app.router.add_get("/", page)
    app.router.add_get("/favicon.ico", favicon)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/datasets", datasets_info)
    app.router.add_get("/api/episodes", episodes_list)
    app.router.add_get(r"/api/episode/{d:\d{1,6}}/{e:\d{1,9}}", episode_get)
    app.router.add_post(r"/api/episode/{d:\d{1,6}}/{e:\d{1,9}}", episode_post)
    app.router.add_get(r"/api/match/{d:\d{1,6}}", match)
    app.router.add_get(r"/video/{d:\d{1,6}}/{e:\d{1,9}}/{c:\d{1,4}}", video)
    return app


def serve(app: web.Application, host: str, port: int, on_start=None) -> None:
    """Run the app until Ctrl-C (or SIGTERM); `on_start(url)` once it listens."""
    import asyncio

    async def main():
        runner = web.AppRunner(app, access_log=None, handle_signals=True)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as e:
            await runner.cleanup()
            raise AnnotateError(
                f"cannot listen on {host} port {port} ({e.strerror or e}): another server "
                "(a second vf annotate?) holds it; pass another --port, or 0 for any free one"
            ) from e
        bound = site._server.sockets[0].getsockname()[1] if port == 0 else port
        shown = f"[{host}]" if ":" in host else host
        if on_start is not None:
            on_start(f"http://{shown}:{bound}/")
        try:
            while True:
                await asyncio.sleep(3600)
        finally:
            await runner.cleanup()

    try:
        asyncio.run(main())
    except (KeyboardInterrupt, web.GracefulExit):
        pass
