"""An episode's critic answers as a rerun recording (.rrd), laid out as `lerobot-dataset-viz`
lays out a dataset (docs/evaluation.md, docs/serving.md).

`vf replay --rrd FILE` and `vf eval --rrd DIR` write one recording per episode through
`write_recording`. As lerobot 0.4.4's `lerobot_dataset_viz.py` does, every entity is logged on
two timelines, `frame_index` (a sequence: LeRobot's frame index of the sampled frame) and
`timestamp` (LeRobot's timestamp in seconds, logged with `set_time(..., timestamp=)` as
lerobot logs it), and each camera under its LeRobot key. The entity paths:

| path | what |
|---|---|
| `observation.images.*` | the frame the critic saw, JPEG (`rr.EncodedImage`) |
| `critic/V_mc`, `critic/p_fail` | the critic's answers (`rr.Scalars`), one per tick |
| `critic/p_fail_threshold` | the alert threshold, the same at every tick |
| `events/alert`, `events/mistake`, `events/takeover` | 1 while it holds, else 0, per tick |
| `log` | a `rr.TextLog` line where each alert, mistake and takeover begins |
| `info` | a static `rr.TextDocument`: the episode, the critic, the encoder |

Frames are logged as JPEG (quality `JPEG_QUALITY`) rather than raw pixels, to keep files small;
each series goes in one `send_columns` call; a default blueprint puts the cameras above the
critic's plot, the events' plot and the log. rerun is imported here, and this module only where a
recording is asked for.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from features.video import VideoMismatch, decode_episode
from vfjax.formats import atomic
from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import TOLERANCE_S, DatasetError, FrameTables, LocalDataset

FRAME_TIMELINE, TIME_TIMELINE = "frame_index", "timestamp"  # lerobot_dataset_viz's timelines
V_MC, P_FAIL, THRESHOLD = "critic/V_mc", "critic/p_fail", "critic/p_fail_threshold"
ALERT, MISTAKE, TAKEOVER = "events/alert", "events/mistake", "events/takeover"
LOG, INFO = "log", "info"
JPEG_QUALITY = 80
# The monitor's colours (features.replay.monitor_figure): V_mc green, p_fail orange, alert red.
COLORS = {
    V_MC: (44, 160, 44), P_FAIL: (255, 127, 14), THRESHOLD: (214, 39, 40),
    ALERT: (214, 39, 40), MISTAKE: (148, 103, 189), TAKEOVER: (31, 119, 180),
}  # fmt: skip
NAMES = {V_MC: "V_mc", P_FAIL: "p_fail", THRESHOLD: "alert threshold", ALERT: "alert",
         MISTAKE: "mistake", TAKEOVER: "takeover"}  # fmt: skip


class RecordingError(VfError):
    """A recording that cannot be written where asked."""


@dataclass(frozen=True)
class EpisodeTrack:
    """One episode's ticks, every array [n] in tick order; a flag left None is not logged."""

    frame_index: np.ndarray  # LeRobot's frame_index of each tick's frame
    timestamp: np.ndarray  # s, LeRobot's timestamp of that frame
    v_mc: np.ndarray
    p_fail: np.ndarray
    threshold: float | None = None  # None: no threshold (then no alert either)
    alert: np.ndarray | None = None  # bool: the sustained alert holds
    mistake: np.ndarray | None = None  # bool: an annotated mistake (V_bin target 0)
    takeover: np.ndarray | None = None  # bool: the operator had taken over

    def __post_init__(self):
        n = len(self.frame_index)
        for name in ("timestamp", "v_mc", "p_fail", "alert", "mistake", "takeover"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} has {len(value)} ticks, frame_index {n}")


def check_target(path: str | Path, *, force: bool = True) -> Path:
    """`path` as a recording's destination: not a directory, and (unless `force`) not a file."""
    path = Path(path)
    if path.is_dir():
        raise RecordingError(f"{path} is a directory; --rrd names the .rrd file to write")
    if path.exists() and not force:
        raise RecordingError(f"{path} exists; pass --force to overwrite it")
    return path


def _blueprint(cameras: list[str]) -> rrb.Blueprint:
    views = [
        rrb.Spatial2DView(origin=c, name=c.removeprefix("observation.images.")) for c in cameras
    ]
    series = [
        rrb.TimeSeriesView(origin="critic", name="critic"),
        rrb.TimeSeriesView(origin="events", name="events"),
        rrb.TextLogView(origin=LOG, name="log"),
    ]
    return rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*views), *series) if views else
                         rrb.Vertical(*series), collapse_panels=False)  # fmt: skip


def write_recording(
    path: str | Path,
    track: EpisodeTrack,
    *,
    name: str,
    info: str = "",
    frames: dict[str, np.ndarray] | None = None,
    frame_ticks: np.ndarray | None = None,
    jpeg_quality: int = JPEG_QUALITY,
) -> Path:
    """Write `track` (and `frames`: camera key -> uint8 [m, H, W, 3] at the ticks `frame_ticks`,
    every tick by default) as the rerun recording `path`, atomically. `name` is the recording's
    application id (lerobot's is `{repo_id}/episode_{episode_index}`); `info` markdown."""
    path = check_target(path)
    frames = frames or {}
    ticks = np.arange(len(track.frame_index)) if frame_ticks is None else frame_ticks
    for camera, images in frames.items():
        if len(images) != len(ticks):
            raise ValueError(f"{camera}: {len(images)} frames for {len(ticks)} ticks")
    rec = rr.RecordingStream(name, recording_id=str(uuid.uuid4()))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = atomic.tmp_path(path)
    try:
        try:
            rec.save(tmp, default_blueprint=_blueprint(list(frames)))
            rec.log(INFO, rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True)
            _log_series(rec, track)
            _log_ticks(rec, track, frames, np.asarray(ticks, np.int64), jpeg_quality)
        finally:
            rec.flush()
            rec.disconnect()  # closes the file
        atomic.replace_files([(tmp, path)])
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _times(track: EpisodeTrack) -> list[rr.TimeColumn]:
    return [
        rr.TimeColumn(FRAME_TIMELINE, sequence=np.asarray(track.frame_index, np.int64)),
        rr.TimeColumn(TIME_TIMELINE, timestamp=np.asarray(track.timestamp, np.float64)),
    ]


def _log_series(rec: rr.RecordingStream, track: EpisodeTrack) -> None:
    """Every series at every tick, each in one `send_columns` call."""
    series = {V_MC: track.v_mc, P_FAIL: track.p_fail}
    if track.threshold is not None:
        series[THRESHOLD] = np.full(len(track.v_mc), track.threshold)
    for entity, flag in ((ALERT, track.alert), (MISTAKE, track.mistake),
                         (TAKEOVER, track.takeover)):  # fmt: skip
        if flag is not None:
            series[entity] = np.asarray(flag, bool)
    for entity, values in series.items():
        style = rr.SeriesLines(colors=[COLORS[entity]], names=[NAMES[entity]])
        rec.log(entity, style, static=True)
        scalars = rr.Scalars.columns(scalars=np.asarray(values, np.float64))
        rec.send_columns(entity, indexes=_times(track), columns=scalars)


def _events(track: EpisodeTrack) -> dict[int, list[tuple[rr.TextLogLevel, str]]]:
    """tick -> the log lines of what begins there: an alert, a mistake, a takeover."""
    threshold = "" if track.threshold is None else f" >= {track.threshold:g}"
    kinds = (
        (track.alert, rr.TextLogLevel.WARN, None),
        (track.mistake, rr.TextLogLevel.INFO, "mistake begins (annotated)"),
        (track.takeover, rr.TextLogLevel.INFO, "operator takeover begins"),
    )
    out: dict[int, list[tuple[rr.TextLogLevel, str]]] = {}
    for flag, level, text in kinds:
        if flag is None:
            continue
        flag = np.asarray(flag, bool)
        for k in np.flatnonzero(flag & ~np.r_[False, flag[:-1]]):
            line = text or f"alert: p_fail {track.p_fail[k]:.3f}{threshold}"
            out.setdefault(int(k), []).append((level, line))
    return out


def _log_ticks(rec, track: EpisodeTrack, frames, ticks: np.ndarray, jpeg_quality: int) -> None:
    """The camera frames at `ticks` and the log lines, tick by tick."""
    events = _events(track)
    at = {int(k): j for j, k in enumerate(ticks)}
    for k in sorted(set(at) | set(events)):
        rec.set_time(FRAME_TIMELINE, sequence=int(track.frame_index[k]))
        rec.set_time(TIME_TIMELINE, timestamp=float(track.timestamp[k]))
        for level, text in events.get(k, ()):
            rec.log(LOG, rr.TextLog(text, level=level))
        if k in at:
            for camera, images in frames.items():
                image = rr.Image(np.ascontiguousarray(images[at[k]]))
                rec.log(camera, image.compress(jpeg_quality=jpeg_quality))


def episode_frames(
    dataset: LocalDataset,
    tables: FrameTables,
    episode_index: int,
    cameras: list[str],
    frame_index: np.ndarray,
    n_frames: int | None = None,
) -> dict[str, np.ndarray]:
    """The frames `frame_index` of an episode, for each camera: uint8 [len(frame_index), H, W,
    3]. `n_frames`: the frame count the store recorded, checked against the dataset's (a
    dataset changed since extraction is a DatasetError, as is a video that does not agree)."""
    refs = {e.episode_index: e for e in dataset.episodes}
    if episode_index not in refs:
        raise DatasetError(dataset.root, "no such episode", episode_index)
    ref = refs[episode_index]
    if n_frames is not None and ref.length != n_frames:
        raise DatasetError(
            dataset.root,
            f"has {ref.length} frames, the feature store recorded {n_frames} (the dataset "
            "changed since extraction)",
            episode_index,
        )
    cols = tables.read(ref)
    out = {}
    for camera in cameras:
        if camera not in ref.videos:
            raise DatasetError(dataset.root, "no video of this camera", episode_index, camera)
        try:
            out[camera] = decode_episode(
                ref.videos[camera], cols["timestamp"], np.asarray(frame_index), dataset.fps,
                TOLERANCE_S,
            )  # fmt: skip
        except VideoMismatch as e:
            raise DatasetError(dataset.root, str(e), episode_index, camera) from None
    return out
