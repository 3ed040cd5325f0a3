"""The frozen encoder's flags, shared by `vf extract`, `vf serve` and `vf demo`, and the hub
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
# One name per meaning wherever the frozen encoder is chosen: --encoder, --encoder-size,
# --encoder-weights. The names restate features/encoders.py's FAMILIES (tests/test_cli.py checks
# it), so that `vf --help` needs no torch.
FAMILY_NAMES = ("dinov3", "efficientnet-lite0")
SIZE_NAMES = "vit-s16, vit-b16 or vit-l16"
EncoderWeights = Annotated[
    Path | None,
    typer.Option(
        help="Encoder weights (local; nothing is downloaded). DINOv3: a Hugging Face model folder, "
        "or Meta's torch.hub .pth file; efficientnet-lite0: a state dict (default: the weights "
        "installed with the package)."
    ),
]
EncoderSize = Annotated[
    str | None,
    typer.Option(
        help=f"DINOv3 size for a .pth file or --random-init: {SIZE_NAMES} (default vit-l16; "
        "efficientnet-lite0 has one size)."
    ),
]
Device = Annotated[
    str | None, typer.Option(help="Torch device (default: cuda if available, else cpu).")
]


def offline() -> None:
    """Weights and datasets come from local paths only: never let a library reach for a hub."""
    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
        os.environ.setdefault(name, "1")
