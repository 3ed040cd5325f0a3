"""The exported critic's files, a Hugging Face model repository as it is (docs/serving.md):
`model.safetensors` and `config.json` (what serving reads), the model card `README.md` and the
run's `training_config.json`.

numpy only: the JAX core writes exports (`vfjax.export`), the PyTorch side reads them
(`features.model_torch`, `features.serve`). The safetensors file is written by hand: an 8-byte
little-endian header length, a JSON header giving each tensor's dtype, shape and byte range,
then the raw little-endian bytes (the `safetensors` package is torch-side; this layer may not
import it, and tests check the files against it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vfjax.formats import atomic
from vfjax.formats.errors import VfError

FORMAT = "vfjax-critic-export"
FORMAT_VERSION = 1
TYPE = "valueformer"  # config.json's `type`: which model the weights are (the format: how stored)
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CARD_FILE = "README.md"  # the model card: the Hub's metadata (YAML front matter) and the text
TRAINING_CONFIG_FILE = "training_config.json"  # the run's config.json, as trained
# Every file of an export, in the order `vfjax.export` writes them (config.json last) and the
# files `vf push` uploads; nothing else belongs in an export directory.
EXPORT_FILES = (WEIGHTS_FILE, TRAINING_CONFIG_FILE, CARD_FILE, CONFIG_FILE)
DEFAULT_THRESHOLD = 0.5

# numpy dtype -> safetensors dtype tag (the format's own names).
_ST_DTYPES = {
    "float32": "F32",
    "float16": "F16",
    "float64": "F64",
    "int64": "I64",
    "int32": "I32",
    "int16": "I16",
    "int8": "I8",
    "uint8": "U8",
    "bool": "BOOL",
}
_NP_DTYPES = {v: k for k, v in _ST_DTYPES.items()}


class ExportError(VfError):
    """A run that cannot be exported, or an export that cannot be read."""


# ------------------------------------------------------------------------------ safetensors


def write_safetensors(
    path: str | Path, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None
) -> None:
    """Write `tensors` (name -> array) as a safetensors file, atomically."""
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blobs, offset = [], 0
    for name in sorted(tensors):
        a = np.asarray(tensors[name])
        if a.dtype.name not in _ST_DTYPES:
            raise ExportError(f"tensor {name!r}: dtype {a.dtype} has no safetensors tag")
        data = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes()
        header[name] = {
            "dtype": _ST_DTYPES[a.dtype.name],
            "shape": list(a.shape),
            "data_offsets": [offset, offset + len(data)],
        }
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned
    with atomic.atomic_open(path, "wb") as f:
        f.write(np.uint64(len(text)).astype("<u8").tobytes())
        f.write(text)
        for data in blobs:
            f.write(data)


def read_safetensors(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(name -> array, metadata) of a safetensors file; checks the byte ranges."""
    raw = Path(path).read_bytes()
    if len(raw) < 8:
        raise ExportError(f"{path}: too short for a safetensors file")
    n = int(np.frombuffer(raw[:8], "<u8")[0])
    if 8 + n > len(raw):
        raise ExportError(f"{path}: header length {n} runs past the end of the file")
    try:
        header = json.loads(raw[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: the header is not JSON ({e})") from None
    metadata = header.pop("__metadata__", {})
    body = memoryview(raw)[8 + n :]
    out = {}
    for name, entry in header.items():
        try:
            start, end = (int(x) for x in entry["data_offsets"])
            shape = [int(x) for x in entry["shape"]]
            tag = entry["dtype"]
        except (KeyError, TypeError, ValueError):
            raise ExportError(f"{path}: tensor {name!r} has a malformed header entry") from None
        if tag not in _NP_DTYPES:
            raise ExportError(
                f"{path}: tensor {name!r} is {tag}; this reader takes {', '.join(_NP_DTYPES)}"
            )
        dtype = np.dtype(_NP_DTYPES[tag]).newbyteorder("<")
        want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if not 0 <= start <= end <= len(body) or end - start != want:
            raise ExportError(
                f"{path}: tensor {name!r} spans bytes [{start}, {end}) of a {len(body)}-byte "
                f"body, its shape {shape} x {dtype.itemsize} bytes needs {want}"
            )
        a = np.frombuffer(body[start:end], dtype=dtype)
        out[name] = a.reshape(shape).astype(dtype.newbyteorder("="))
    return out, metadata


def load_export_config(directory: str | Path) -> dict[str, Any]:
    """An export's config.json, checked for its format tag and version."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise ExportError(f"{directory}: not an export (no {CONFIG_FILE}); run `vf export` first")
    config = json.loads(path.read_text())
    if config.get("format") != FORMAT or config.get("format_version") != FORMAT_VERSION:
        raise ExportError(
            f"{path}: format {config.get('format')!r} version {config.get('format_version')!r}, "
            f"this vfjax reads {FORMAT!r} version {FORMAT_VERSION}"
        )
    if config.get("type", TYPE) != TYPE:
        raise ExportError(f"{path}: type {config.get('type')!r}, this vfjax serves {TYPE!r}")
    if not (Path(directory) / WEIGHTS_FILE).is_file():
        raise ExportError(f"{directory}: no {WEIGHTS_FILE}")
    return config


def check_complete_export(directory: str | Path) -> dict[str, Any]:
    """An export's config.json, once every file of `EXPORT_FILES` is there (what a Hub model
    repository must hold; serving needs only the weights and config.json)."""
    config = load_export_config(directory)
    missing = [name for name in EXPORT_FILES if not (Path(directory) / name).is_file()]
    if missing:
        raise ExportError(
            f"{directory}: an incomplete export, no {', '.join(missing)}; rerun `vf export` "
            "(with --force) to write every file"
        )
    return config
