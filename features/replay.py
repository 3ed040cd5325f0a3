"""`vf replay`: stream a recorded episode through a running critic server, as a policy client.

The episode is sampled at the server's stride exactly as `vf extract` samples it (the frames
nearest t0, t0 + stride_s, ...), so tick k of the replay is store row k of the episode. Ticks go
out at the recorded rate (`speed` 1; 0 sends each as soon as the previous is answered). The
answers go to `answers.parquet`, keyed like LeRobot's frame tables (`index`, `episode_index`,
`frame_index`) so they join the dataset, and `monitor.png` draws the paper's monitor: a camera
frame, `V_mc` in green, `p_fail` in orange and the alert threshold in red; `--rrd FILE` adds the
episode as a rerun recording (`features.rerun_rec`: every camera at every tick, the answers).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from features.video import VideoMismatch, decode_episode
from vfjax.client import CriticClient
from vfjax.formats.lerobot import (
    TOLERANCE_S,
    DatasetError,
    FrameTables,
    open_dataset,
    sample_indices,
)

ANSWER_COLUMNS = (
    "index", "episode_index", "frame_index", "timestamp", "v_mc", "v_bin", "p_fail", "alert",
    "threshold", "latency_ms", "server_ms", "encode_ms", "head_ms",
)  # fmt: skip


@dataclass
class ReplayResult:
    answers: dict[str, np.ndarray]
    metadata: dict[str, Any]
    out: Path
    lines: list[str] = field(default_factory=list)


def load_episode(dataset: Path, episode: int, cameras: list[str], stride_s: float):
    """(frame columns, sampled frame indices, {camera: uint8 [k, H, W, 3]}, fps, duration_s)."""
    ds = open_dataset(dataset)
    ds.check_cameras(tuple(cameras))
    refs = {e.episode_index: e for e in ds.episodes}
    if episode not in refs:
        raise DatasetError(ds.root, f"no episode {episode} (it has {len(refs)})", episode)
    ref = refs[episode]
    cols = FrameTables(ds).read(ref)
    keep = sample_indices(cols["timestamp"], stride_s, ds.fps)
    frames = {}
    for camera in cameras:
        if camera not in ref.videos:
            raise DatasetError(ds.root, "no video of this camera", episode, camera)
        try:
            frames[camera] = decode_episode(
                ref.videos[camera], cols["timestamp"], keep, ds.fps, TOLERANCE_S
            )
        except VideoMismatch as e:
            raise DatasetError(ds.root, str(e), episode, camera) from None
    return cols, keep, frames, ds.fps, ref.length / ds.fps


def replay(
    dataset: str | Path,
    episode: int,
    uri: str,
    out: str | Path,
    *,
    speed: float = 1.0,
    send_duration: bool = True,
    force: bool = False,
    rrd: str | Path | None = None,
) -> ReplayResult:
    """Stream the episode through the server at `uri`; write answers.parquet and monitor.png
    to `out`, and with `rrd` the episode as a rerun recording (`features.rerun_rec`)."""
    out = Path(out)
    targets = [out / "answers.parquet", out / "monitor.png"]
    if any(p.exists() for p in targets) and not force:
        raise ValueError(f"{out} already holds a replay; pass --force to overwrite it")
    if rrd is not None:
        from features.rerun_rec import check_target

        rrd = check_target(rrd, force=force)
    client = CriticClient(uri)
    try:
        meta = client.metadata
        cameras, stride = list(meta["cameras"]), float(meta["stride_s"])
        cols, keep, frames, _fps, duration = load_episode(Path(dataset), episode, cameras, stride)
        ts = cols["timestamp"]
        rows: dict[str, list] = {c: [] for c in ANSWER_COLUMNS}
        start = time.perf_counter()
        for k, i in enumerate(keep):
            if speed > 0:  # the recorded rate: tick k leaves (ts[i] - ts[0]) / speed after start
                delay = start + (ts[i] - ts[keep[0]]) / speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            sent = time.perf_counter()
            try:
                answer = client.infer(
                    {c: frames[c][k] for c in cameras},
                    cols["state"][i],
                    float(ts[i]),  # LeRobot's timestamp: what the store's rows, and training, saw
                    reset=k == 0,
                    episode_duration_s=duration if send_duration else None,
                )
            except Exception as e:  # an error reply, or the connection lost
                raise ValueError(
                    f"{dataset}: episode {episode}, tick {k} (frame {int(i)}, {ts[i]:.2f} s): "
                    f"{uri} answered {type(e).__name__}: {e}; nothing written to {out}"
                ) from e
            latency = 1e3 * (time.perf_counter() - sent)
            timing = answer["timing_ms"]
            values = (
                int(cols["index"][i]), episode, int(i), float(ts[i]), answer["v_mc"],
                answer["v_bin"], answer["p_fail"], answer["alert"], answer["threshold"],
                latency, timing["total"], timing["encode"], timing["head"],
            )  # fmt: skip
            for c, v in zip(ANSWER_COLUMNS, values, strict=True):
                rows[c].append(v)
    finally:
        client.close()
    answers = {c: np.asarray(v) for c, v in rows.items()}
    out.mkdir(parents=True, exist_ok=True)
    _write_parquet(targets[0], answers)
    shown = int(np.argmax(answers["p_fail"]))
    monitor_figure(
        targets[1], answers, frames[cameras[0]][shown], shown, meta, f"episode {episode}"
    )
    lat = answers["latency_ms"]
    lines = [
        f"replayed episode {episode} of {dataset}: {len(keep)} ticks every {stride:g} s "
        f"through {uri}",
        f"  encoder: {meta['encoder']}",
        f"  V_mc {answers['v_mc'][0]:.3f} -> {answers['v_mc'][-1]:.3f}; max p_fail "
        f"{answers['p_fail'].max():.3f} at {answers['timestamp'][shown]:.1f} s; "
        f"{int(answers['alert'].sum())} alert tick(s) at threshold {meta['threshold']:g}",
        f"  round trip: mean {lat.mean():.1f} ms, p90 {np.percentile(lat, 90):.1f} ms",
        f"  wrote {targets[0]} and {targets[1]}",
    ]
    if rrd is not None:
        takeover = cols["takeover"][keep] if "takeover" in cols else None
        record(rrd, answers, frames, meta, Path(dataset), episode, takeover)
        lines.append(f"  wrote {rrd} (open it with `rerun {rrd}`)")
    return ReplayResult(answers, meta, out, lines)


def record(rrd, answers, frames, meta, dataset: Path, episode: int, takeover=None) -> Path:
    """The replay as a rerun recording: every camera at every tick, the answers, the server's
    alert and threshold, the dataset's takeover flag where it has one."""
    from features.rerun_rec import EpisodeTrack, write_recording

    track = EpisodeTrack(
        frame_index=answers["frame_index"], timestamp=answers["timestamp"],
        v_mc=answers["v_mc"], p_fail=answers["p_fail"], threshold=float(meta["threshold"]),
        alert=answers["alert"].astype(bool), takeover=takeover,
    )  # fmt: skip
    info = (
        f"**vf replay** of episode {episode} of `{dataset}`, {len(answers['v_mc'])} ticks every "
        f"{float(meta['stride_s']):g} s through the live critic.\n\n"
        f"- encoder: {meta['encoder']}\n"
        f"- alert: {meta.get('alert_rule', 'p_fail >= threshold')}, threshold "
        f"{float(meta['threshold']):g} ({meta.get('threshold_source', 'the server')})"
    )
    return write_recording(
        rrd, track, name=f"{dataset.name}/episode_{episode}", info=info, frames=frames
    )


def _write_parquet(path: Path, answers: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({k: answers[k] for k in ANSWER_COLUMNS}), path)


def monitor_figure(
    path: Path,
    answers: dict[str, np.ndarray],
    frame: np.ndarray,
    shown: int,
    meta: dict[str, Any],
    title: str,
) -> None:
    """The paper's teaser monitor: the frame at tick `shown`, V_mc (green), p_fail (orange)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = answers["timestamp"] - answers["timestamp"][0]
    fig, (ax_img, ax) = plt.subplots(
        1, 2, figsize=(11, 3.6), gridspec_kw={"width_ratios": [1, 1.8]}
    )
    ax_img.imshow(frame)
    ax_img.set_axis_off()
    alert = bool(answers["alert"][shown])
    ax_img.set_title(
        f"t = {t[shown]:.1f} s   V = {answers['v_mc'][shown]:.2f}   "
        f"p_fail = {answers['p_fail'][shown]:.2f}" + ("   VALUE ALERT" if alert else ""),
        fontsize=9,
        color="red" if alert else "black",
    )
    ax.plot(t, answers["v_mc"], color="tab:green", lw=2, label="$V_{mc}$")
    ax.plot(t, answers["p_fail"], color="tab:orange", lw=2, label="$p_{fail} = 1 - V_{bin}$")
    ax.axhline(meta["threshold"], color="red", ls="--", lw=1, label="alert threshold")
    ax.axvline(t[shown], color="grey", lw=0.8)
    on = answers["alert"].astype(bool)
    if on.any():
        ax.fill_between(t, 0, 1, where=on, color="red", alpha=0.08, step="mid")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time in episode (s)")
    ax.set_title(f"{title}: live critic answers", fontsize=10)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
