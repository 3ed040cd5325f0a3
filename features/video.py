"""Decode one episode's video at once and check it against the parquet's timestamps.

lerobot's own `decode_video_frames` fetches the frames at given timestamps (a fresh seek per
call) and cannot tell whether a video holds more or fewer frames than the parquet. Here one pass
of PyAV (the library lerobot uses for video metadata, with its bundled FFmpeg: AV1 through
dav1d, H.264, MPEG-4) decodes every frame of the episode's segment, checks each frame's time
against the parquet and converts to RGB only the sampled frames. One pass per episode is about
ten times faster per frame than reading a dataset item by item.

`video_duration` reads only a file's header: the extraction's plan opens every video once with
it, so that a file that cannot be opened (a truncated mp4 has lost its index) or a v3.0 segment
past the file's end is refused before anything is encoded. Every message names the file.
"""

from __future__ import annotations

import math
from pathlib import Path

import av
import numpy as np

from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import VideoSegment


class VideoMismatch(VfError):
    """The video does not agree with the parquet (frame count, timestamps) or cannot be read."""


# What FFmpeg makes of an mp4 cut off before its index (the `moov` box, written last)
NO_STREAM = "no video stream can be read from it (is it cut off?)"


def video_duration(path: Path) -> float:
    """Seconds of the file's first video stream, from its header (inf where it records none)."""
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoMismatch(f"cannot open video file {path}: {NO_STREAM}")
            stream = container.streams.video[0]
            if stream.duration is not None:
                return float(stream.duration * stream.time_base)
            if container.duration is not None:
                return container.duration / av.time_base
            return math.inf
    except FileNotFoundError:
        raise VideoMismatch(f"video file {path} is missing") from None
    except av.error.FFmpegError as e:
        raise VideoMismatch(f"cannot open video file {path} ({e})") from e


def _where(segment: VideoSegment) -> str:
    """The file, and for a v3.0 segment the episode's place in it."""
    if segment.end_s is None and segment.start_s == 0:
        return str(segment.path)
    end = f"{segment.end_s:.3f} s" if segment.end_s is not None else "the end"
    return f"{segment.path}, the episode table's {segment.start_s:.3f} s to {end}"


def decode_episode(
    segment: VideoSegment,
    timestamps: np.ndarray,
    keep: np.ndarray,
    fps: float,
    tolerance_s: float,
) -> np.ndarray:
    """The frames `keep` (indices into `timestamps`) of an episode as uint8 [len(keep), H, W, 3].

    timestamps are the parquet's, relative to the episode start; every decoded frame of the
    segment must sit at its timestamp within tolerance_s, and the counts must agree.
    """
    half = 0.5 / fps
    where = _where(segment)
    wanted = {int(i): j for j, i in enumerate(keep)}
    out: list[np.ndarray | None] = [None] * len(keep)
    count = 0
    try:
        with av.open(str(segment.path)) as container:
            if not container.streams.video:
                raise VideoMismatch(f"cannot decode {segment.path}: {NO_STREAM}")
            stream = container.streams.video[0]
            # Slice threads, not frame threads ("AUTO" / "FRAME"): with frame threads a decode
            # loop left before the file's end (every v3.0 episode but the last, every refused
            # video) can hang for good once torchvision is imported (PyAV issues #1849, #1861;
            # seen here with the encoder loaded). dav1d (AV1) threads on its own either way.
            stream.thread_type = "SLICE"
            if segment.start_s > 0:
                # Seek lands on the keyframe at or before the start; earlier frames are skipped.
                container.seek(int(segment.start_s / stream.time_base), stream=stream)
            for frame in container.decode(stream):
                if frame.time is None:
                    raise VideoMismatch(f"frame {count} has no timestamp ({where})")
                t = frame.time - segment.start_s
                if t < -half:
                    continue
                if segment.end_s is not None and frame.time >= segment.end_s - half:
                    break
                if count >= len(timestamps):
                    raise VideoMismatch(
                        f"the video has more frames than the parquet's {len(timestamps)} "
                        f"(frame {count} at {t:.4f} s; {where})"
                    )
                if abs(t - timestamps[count]) > tolerance_s:
                    raise VideoMismatch(
                        f"frame {count} is at {t:.4f} s in the video, {timestamps[count]:.4f} s "
                        f"in the parquet (tolerance {tolerance_s} s; {where})"
                    )
                if count in wanted:
                    out[wanted[count]] = frame.to_ndarray(format="rgb24")
                count += 1
    except FileNotFoundError:
        raise VideoMismatch(f"video file {segment.path} is missing") from None
    except av.error.FFmpegError as e:
        raise VideoMismatch(f"cannot decode {segment.path} ({e})") from e
    if count != len(timestamps):
        raise VideoMismatch(
            f"the video has {count} frames, the parquet has {len(timestamps)} ({where})"
        )
    return np.stack(out)
