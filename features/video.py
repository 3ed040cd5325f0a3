"""Decode one episode's video at once and check it against the parquet's timestamps.

lerobot's own `decode_video_frames` fetches the frames at given timestamps (a fresh seek per
call) and cannot tell whether a video holds more or fewer frames than the parquet. Here one pass
of PyAV (the library lerobot uses for video metadata, with its bundled FFmpeg: AV1 through
dav1d, H.264, MPEG-4) decodes every frame of the episode's segment, checks each frame's time
against the parquet and converts to RGB only the sampled frames. One pass per episode is about
ten times faster per frame than reading a dataset item by item.
"""

from __future__ import annotations

import av
import numpy as np

from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import VideoSegment


class VideoMismatch(VfError):
    """The video does not agree with the parquet (frame count, timestamps) or cannot be read."""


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
    wanted = {int(i): j for j, i in enumerate(keep)}
    out: list[np.ndarray | None] = [None] * len(keep)
    count = 0
    try:
        with av.open(str(segment.path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # FFmpeg's frame threads; the decode releases the GIL
            if segment.start_s > 0:
                # Seek lands on the keyframe at or before the start; earlier frames are skipped.
                container.seek(int(segment.start_s / stream.time_base), stream=stream)
            for frame in container.decode(stream):
                if frame.time is None:
                    raise VideoMismatch(f"frame {count} has no timestamp")
                t = frame.time - segment.start_s
                if t < -half:
                    continue
                if segment.end_s is not None and frame.time >= segment.end_s - half:
                    break
                if count >= len(timestamps):
                    raise VideoMismatch(
                        f"the video has more frames than the parquet's {len(timestamps)} "
                        f"(frame {count} at {t:.4f} s)"
                    )
                if abs(t - timestamps[count]) > tolerance_s:
                    raise VideoMismatch(
                        f"frame {count} is at {t:.4f} s in the video, {timestamps[count]:.4f} s "
                        f"in the parquet (tolerance {tolerance_s} s)"
                    )
                if count in wanted:
                    out[wanted[count]] = frame.to_ndarray(format="rgb24")
                count += 1
    except FileNotFoundError:
        raise VideoMismatch(f"video file {segment.path} is missing") from None
    except (av.error.FFmpegError, IndexError) as e:  # IndexError: the file has no video stream
        raise VideoMismatch(f"cannot decode {segment.path} ({e})") from e
    if count != len(timestamps):
        raise VideoMismatch(f"the video has {count} frames, the parquet has {len(timestamps)}")
    return np.stack(out)
