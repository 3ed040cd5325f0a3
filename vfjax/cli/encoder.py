"""The DINOv3 encoder's flags, shared by `vf extract`, `vf serve` and `vf demo`, and the hub
switch-off."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

Bf16 = Annotated[
    bool, typer.Option(help="Encode under bfloat16 autocast (faster; changes features slightly).")
]
Tf32 = Annotated[bool, typer.Option(help="Allow TF32 matmuls on CUDA (ignored on the CPU).")]
# One name per meaning wherever the frozen encoder is chosen: --encoder-size, --encoder-weights.
SIZE_NAMES = "vit-s16, vit-b16 or vit-l16"
EncoderWeights = Annotated[
    Path | None,
    typer.Option(
        help="DINOv3 weights: a Hugging Face model folder, or Meta's torch.hub .pth file "
        "(local; nothing is downloaded)."
    ),
]
Device = Annotated[
    str | None, typer.Option(help="Torch device (default: cuda if available, else cpu).")
]


def offline() -> None:
    """Weights and datasets come from local paths only: never let a library reach for a hub."""
    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
        os.environ.setdefault(name, "1")
