"""Views: which cameras a frame is seen through, and the fixed ROI crops of them.

A view is one camera image, whole or cropped to a fixed box; each view becomes one CLS token in
the feature store, in the order of the view file. Boxes are fractions of the image (left, top,
right, bottom), so one view file serves datasets recorded at different resolutions. The file is
TOML (docs/feature_store.md shows one); `vf views show` prints the active set as such a file and
`vf views draw` renders the boxes on a real frame so a user can adjust them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vfjax.formats.errors import VfError


class ViewsError(VfError):
    """A views file or view set that is not valid; the message names the file and the view."""


Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class View:
    name: str
    camera: str  # the LeRobot feature key, e.g. observation.images.cam_high
    box: Box | None = None  # (left, top, right, bottom) as fractions; None = the whole image

    def pixel_box(self, height: int, width: int) -> tuple[int, int, int, int]:
        """(top, bottom, left, right) rows and columns of the crop in an image of this size."""
        if self.box is None:
            return 0, height, 0, width
        left, top, right, bottom = self.box
        x0, x1 = round(left * width), round(right * width)
        y0, y1 = round(top * height), round(bottom * height)
        # A box thinner than a pixel would round to nothing; keep at least one row and column.
        return y0, max(y1, y0 + 1), x0, max(x1, x0 + 1)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "camera": self.camera,
            "box": None if self.box is None else list(self.box),
        }


@dataclass(frozen=True)
class ViewSet:
    views: tuple[View, ...]
    source: str = "built-in ALOHA default"  # where the set came from, for messages

    def __post_init__(self):
        if not self.views:
            raise ViewsError(f"{self.source}: no views")
        names = [v.name for v in self.views]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ViewsError(
                f"{self.source}: view names must be unique, repeated: {', '.join(dupes)}"
            )

    @property
    def cameras(self) -> tuple[str, ...]:
        """The distinct cameras, in first-use order."""
        return tuple(dict.fromkeys(v.camera for v in self.views))

    def to_json(self) -> list[dict]:
        return [v.to_json() for v in self.views]

    def to_toml(self) -> str:
        lines = [
            f"# Views of one frame, in feature-store order ({self.source}).",
            "# box = [left, top, right, bottom] as fractions of the image; no box = whole image.",
        ]
        for v in self.views:
            lines += ["", "[[views]]", f'name = "{v.name}"', f'camera = "{v.camera}"']
            if v.box is not None:
                lines.append("box = [" + ", ".join(f"{x:g}" for x in v.box) + "]")
        return "\n".join(lines) + "\n"


def _camera(name: str) -> str:
    return f"observation.images.{name}"


# The paper's six views on the common ALOHA layout: three cameras and a gripper ROI in each. The
# boxes are starting points (the wrist cameras see the fingers in the lower middle of the image,
# the top camera sees the workspace in its centre); check them with `vf views draw`.
ALOHA_VIEWS = ViewSet(
    (
        View("cam_high", _camera("cam_high")),
        View("cam_left_wrist", _camera("cam_left_wrist")),
        View("cam_right_wrist", _camera("cam_right_wrist")),
        View("cam_high_roi", _camera("cam_high"), (0.25, 0.25, 0.75, 0.85)),
        View("cam_left_wrist_roi", _camera("cam_left_wrist"), (0.2, 0.4, 0.8, 1.0)),
        View("cam_right_wrist_roi", _camera("cam_right_wrist"), (0.2, 0.4, 0.8, 1.0)),
    )
)


# Where a new views file puts each camera's ROI before the user moves it: the centre of the
# image, lower half (where a wrist camera sees the fingers and a fixed camera the table).
DEFAULT_ROI: Box = (0.25, 0.35, 0.75, 0.95)


def views_for_cameras(cameras, source: str = "the dataset's cameras") -> ViewSet:
    """A start for a dataset's views: every camera whole, then one ROI of each (DEFAULT_ROI),
    named after the camera key's last part, in the paper's order (cameras, then their ROIs)."""
    names = [c.removeprefix("observation.images.").replace(".", "_") for c in cameras]
    whole = [View(n, c) for n, c in zip(names, cameras, strict=True)]
    rois = [View(f"{n}_roi", c, DEFAULT_ROI) for n, c in zip(names, cameras, strict=True)]
    return ViewSet(tuple(whole + rois), source=source)


def load_views(path: str | Path | None) -> ViewSet:
    """The views of a TOML file, or the ALOHA default when path is None."""
    if path is None:
        return ALOHA_VIEWS
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ViewsError(f"{path}: no such views file") from None
    except tomllib.TOMLDecodeError as e:
        raise ViewsError(f"{path}: not valid TOML ({e})") from None
    entries = doc.get("views")
    if not isinstance(entries, list) or not entries:
        raise ViewsError(f"{path}: needs one or more [[views]] tables")
    unknown = sorted(set(doc) - {"views"})
    if unknown:
        raise ViewsError(f"{path}: unknown top-level keys {', '.join(unknown)}")
    return ViewSet(tuple(_view(path, k, e) for k, e in enumerate(entries, 1)), source=str(path))


def _view(path: Path, k: int, entry: dict) -> View:
    where = f"{path}: view {k}"
    unknown = sorted(set(entry) - {"name", "camera", "box"})
    if unknown:
        raise ViewsError(f"{where}: unknown keys {', '.join(unknown)} (name, camera, box)")
    name, camera = entry.get("name"), entry.get("camera")
    if not isinstance(name, str) or not name:
        raise ViewsError(f"{where}: needs a name")
    if not isinstance(camera, str) or not camera:
        raise ViewsError(
            f"{where} ({name}): needs a camera (a LeRobot key such as {_camera('cam_high')})"
        )
    box = entry.get("box")
    if box is None:
        return View(name, camera)
    if not (
        isinstance(box, list) and len(box) == 4 and all(isinstance(x, int | float) for x in box)
    ):
        raise ViewsError(f"{where} ({name}): box must be [left, top, right, bottom], got {box!r}")
    left, top, right, bottom = (float(x) for x in box)
    if not (0.0 <= left < right <= 1.0 and 0.0 <= top < bottom <= 1.0):
        raise ViewsError(
            f"{where} ({name}): box {box} must satisfy 0 <= left < right <= 1 and "
            "0 <= top < bottom <= 1 (fractions of the image width and height)"
        )
    return View(name, camera, (left, top, right, bottom))


# Distinct colours for up to eight boxes; more views reuse them.
_COLOURS = (
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
)


def draw_views(frames: dict[str, np.ndarray], views: ViewSet, out: Path) -> None:
    """Write a PNG of each camera's frame side by side, with a 10 % grid and every view's box.

    frames maps camera key to one RGB uint8 image (H, W, 3).
    """
    from PIL import Image, ImageDraw

    panels = []
    for camera in views.cameras:
        image = Image.fromarray(frames[camera]).convert("RGB")
        draw = ImageDraw.Draw(image)
        w, h = image.size
        for k in range(1, 10):  # faint grid at tenths, to read box fractions off the picture
            draw.line([(k * w / 10, 0), (k * w / 10, h)], fill=(128, 128, 128), width=1)
            draw.line([(0, k * h / 10), (w, k * h / 10)], fill=(128, 128, 128), width=1)
            draw.text((k * w / 10 + 2, 2), f".{k}", fill=(255, 255, 255))
            draw.text((2, k * h / 10 + 2), f".{k}", fill=(255, 255, 255))
        draw.text((4, h - 14), camera, fill=(255, 255, 255))
        for j, view in enumerate(views.views):
            if view.camera != camera or view.box is None:
                continue
            y0, y1, x0, x1 = view.pixel_box(h, w)
            colour = _COLOURS[j % len(_COLOURS)]
            draw.rectangle([x0, y0, x1 - 1, y1 - 1], outline=colour, width=3)
            draw.text((x0 + 5, y0 + 5), view.name, fill=colour)
        panels.append(image)
    height = max(p.size[1] for p in panels)
    panels = [p.resize((round(p.size[0] * height / p.size[1]), height)) for p in panels]
    sheet = Image.new("RGB", (sum(p.size[0] for p in panels), height))
    x = 0
    for p in panels:
        sheet.paste(p, (x, 0))
        x += p.size[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
