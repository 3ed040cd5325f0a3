"""The frozen DINOv3 encoder (the `dinov3` family of features/encoders.py): loading, and the
fused <-> split q/k/v conversion.

The model is transformers' `DINOv3ViTModel` throughout. Its weights come from a local Hugging
Face folder (`config.json` + safetensors), or from Meta's official checkpoint (the torch.hub
`.pth` of github.com/facebookresearch/dinov3), whose attention keeps q, k and v fused in one
`qkv` projection. `hub_to_hf` splits that layout into transformers' `q_proj` / `k_proj` /
`v_proj`, `hf_to_hub` fuses it back (the paper's serving stack loads through torch.hub); the two
are exact inverses. Nothing is ever downloaded, and a random-initialised encoder is only built
when asked for by name.

Resolution: the paper encodes at 518 x 518, a DINOv2 number (37 patches of 14 px). DINOv3 has
16-px patches, and 518 / 16 = 32.375: the patch embedding would silently drop the last 6 rows
and columns. Resolutions here must be multiples of 16; 512 (32 x 32 patches) is the paper's
setting made exact, and the default.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from pathlib import Path

import torch

from features.encoders import EncoderError, sha256_files

# transformers imports jax (and TensorFlow) whenever they are installed; the JAX side shares this
# environment, and features/ never imports jax (docs/design.md). Only effective before the first
# transformers import, which in this package is here.
os.environ.setdefault("USE_FLAX", "0")
os.environ.setdefault("USE_TF", "0")
from transformers import DINOv3ViTConfig, DINOv3ViTModel

PATCH = 16
DEFAULT_SIZE = "vit-l16"
DEFAULT_RESOLUTION = 512
# The LVD-1689M backbones of Meta's torch.hub (dinov3/hub/backbones.py), as transformers' config.
SIZES: dict[str, dict] = {
    "vit-s16": dict(
        hidden_size=384, intermediate_size=1536, num_hidden_layers=12, num_attention_heads=6
    ),
    "vit-b16": dict(
        hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12
    ),
    "vit-l16": dict(
        hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16
    ),
}
_COMMON = dict(
    patch_size=PATCH,
    num_register_tokens=4,
    layer_norm_eps=1e-5,
    rope_theta=100.0,
    hidden_act="gelu",
    use_gated_mlp=False,
    query_bias=True,
    key_bias=False,  # Meta's qkv bias masks the key part to zero (mask_k_bias)
    value_bias=True,
    proj_bias=True,
    mlp_bias=True,
)


def dinov3_config(size: str, **overrides) -> DINOv3ViTConfig:
    """transformers' config of a named size; overrides make small test models of the same kind."""
    if size not in SIZES:
        raise EncoderError(f"unknown DINOv3 size {size!r}; one of {', '.join(SIZES)}")
    return DINOv3ViTConfig(**{**_COMMON, **SIZES[size], **overrides})


def check_resolution(resolution: int, patch: int = PATCH) -> None:
    """DINOv3's input-size rule (the `dinov3` family's, features/encoders.py)."""
    from features.encoders import FAMILIES

    dataclasses.replace(FAMILIES["dinov3"], multiple=patch).check_resolution(resolution)


# ------------------------------------------------------------------- fused <-> split q/k/v

# Meta's names -> transformers' names, per block and for the embedding and final norm.
_BLOCK_KEYS = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "attn.proj.weight": "attention.o_proj.weight",
    "attn.proj.bias": "attention.o_proj.bias",
    "ls1.gamma": "layer_scale1.lambda1",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "mlp.fc1.weight": "mlp.up_proj.weight",
    "mlp.fc1.bias": "mlp.up_proj.bias",
    "mlp.fc2.weight": "mlp.down_proj.weight",
    "mlp.fc2.bias": "mlp.down_proj.bias",
    "ls2.gamma": "layer_scale2.lambda1",
}
_TOP_KEYS = {
    "cls_token": "embeddings.cls_token",
    "storage_tokens": "embeddings.register_tokens",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.bias",
    "norm.weight": "norm.weight",
    "norm.bias": "norm.bias",
}
# Keys of Meta's checkpoints that eval never uses (the SAT-493M ViT-L's local-crop CLS norm).
_UNUSED_HUB_KEYS = ("local_cls_norm.weight", "local_cls_norm.bias")


def rope_periods(config: DINOv3ViTConfig) -> torch.Tensor:
    """Meta's `rope_embed.periods` buffer, as its RopePositionEmbedding computes it."""
    head_dim = config.hidden_size // config.num_attention_heads
    exponent = 2 * torch.arange(head_dim // 4, dtype=torch.float32) / (head_dim // 2)
    return config.rope_theta**exponent


def hub_to_hf(hub: dict[str, torch.Tensor], config: DINOv3ViTConfig) -> dict[str, torch.Tensor]:
    """Meta's fused-qkv state dict -> a state dict for transformers' DINOv3ViTModel(config)."""
    d, n_layers = config.hidden_size, config.num_hidden_layers
    hub = {k: v for k, v in hub.items() if k not in _UNUSED_HUB_KEYS}
    required = set(_TOP_KEYS) | {"mask_token"}
    for i in range(n_layers):
        required |= {f"blocks.{i}.{k}" for k in (*_BLOCK_KEYS, "attn.qkv.weight", "attn.qkv.bias")}
    # The RoPE periods are recomputed from rope_theta, and the bias mask exists only in
    # checkpoints trained with mask_k_bias; both are checked when present.
    optional = {"rope_embed.periods"} | {f"blocks.{i}.attn.qkv.bias_mask" for i in range(n_layers)}
    unknown = sorted(set(hub) - required - optional)
    if unknown:
        raise EncoderError(
            f"checkpoint has keys this DINOv3 layout does not know: {', '.join(unknown[:6])}"
        )
    missing = sorted(required - set(hub))
    if missing:
        raise EncoderError(
            f"checkpoint lacks {', '.join(missing[:6])} (is it a {n_layers}-layer DINOv3 ViT?)"
        )
    if "rope_embed.periods" in hub and not torch.allclose(
        hub["rope_embed.periods"].float(), rope_periods(config)
    ):
        raise EncoderError(f"checkpoint's RoPE periods do not match rope_theta={config.rope_theta}")
    out = {new: hub[old] for old, new in _TOP_KEYS.items()}
    out["embeddings.mask_token"] = hub["mask_token"].reshape(1, 1, d)  # Meta keeps it (1, d)
    for i in range(n_layers):
        src, dst = f"blocks.{i}.", f"layer.{i}."
        out |= {dst + new: hub[src + old] for old, new in _BLOCK_KEYS.items()}
        weight, bias = hub[src + "attn.qkv.weight"], hub[src + "attn.qkv.bias"]
        if weight.shape != (3 * d, d):
            raise EncoderError(
                f"{src}attn.qkv.weight is {tuple(weight.shape)}, expected {(3 * d, d)}"
            )
        mask = hub.get(src + "attn.qkv.bias_mask")
        k_bias = bias[d : 2 * d] if mask is None else bias[d : 2 * d] * mask[d : 2 * d]
        if torch.any(k_bias != 0):
            raise EncoderError(
                f"{src}attn.qkv has a live key bias, which DINOv3ViTModel (key_bias=False) lacks"
            )
        for part, (w, b) in zip(
            ("q", "k", "v"), zip(weight.chunk(3), bias.chunk(3), strict=True), strict=True
        ):
            out[f"{dst}attention.{part}_proj.weight"] = w
            if part != "k":
                out[f"{dst}attention.{part}_proj.bias"] = b
    return out


def hf_to_hub(hf: dict[str, torch.Tensor], config: DINOv3ViTConfig) -> dict[str, torch.Tensor]:
    """transformers' split q/k/v state dict -> Meta's fused-qkv layout (with its key-bias mask)."""
    d = config.hidden_size
    out = {old: hf[new] for old, new in _TOP_KEYS.items()}
    out["mask_token"] = hf["embeddings.mask_token"].reshape(1, d)
    out["rope_embed.periods"] = rope_periods(config)
    for i in range(config.num_hidden_layers):
        src, dst = f"layer.{i}.attention.", f"blocks.{i}."
        out |= {dst + old: hf[f"layer.{i}.{new}"] for old, new in _BLOCK_KEYS.items()}
        q_b, v_b = hf[src + "q_proj.bias"], hf[src + "v_proj.bias"]
        out[dst + "attn.qkv.weight"] = torch.cat([hf[src + f"{p}_proj.weight"] for p in "qkv"])
        out[dst + "attn.qkv.bias"] = torch.cat([q_b, torch.zeros_like(q_b), v_b])
        out[dst + "attn.qkv.bias_mask"] = torch.cat(
            [torch.ones_like(q_b), torch.zeros_like(q_b), torch.ones_like(v_b)]
        )
    return out


# ---------------------------------------------------------------------------------- loading


def _size_of(config: DINOv3ViTConfig) -> str | None:
    for name, dims in SIZES.items():
        if all(getattr(config, k) == v for k, v in dims.items()):
            return name
    return None


def load_model(
    weights: Path | None,
    size: str = DEFAULT_SIZE,
    random_init: bool = False,
    seed: int = 0,
    config: DINOv3ViTConfig | None = None,
) -> tuple[DINOv3ViTModel, dict]:
    """The frozen model and the weights part of its EncoderInfo.

    weights: a Hugging Face folder, or Meta's `.pth`. Without weights, random_init must be True
    (tests, demos, speed measurements); config (default: `dinov3_config(size)`) then gives the
    architecture, with transformers' own initialisation under torch.manual_seed(seed).
    """
    if weights is None and not random_init:
        raise EncoderError(
            "no encoder weights: pass a DINOv3 Hugging Face folder or Meta's .pth checkpoint, or "
            "ask for a random-initialised encoder explicitly (features then mean nothing)"
        )
    if weights is not None and random_init:
        raise EncoderError("weights and a random-initialised encoder are exclusive: choose one")
    if weights is None:
        config = config or dinov3_config(size)
        torch.manual_seed(seed)
        model = DINOv3ViTModel(config)
        info = dict(
            weights=None, weights_format=None, weights_sha256=None, random_init=True, seed=seed
        )
    else:
        weights = Path(weights).expanduser().resolve()
        if weights.is_dir():
            model, files = _load_hf_folder(weights)
            info = dict(weights_format="hf-folder")
        elif weights.is_file():
            config = config or dinov3_config(size)
            model, files = _load_hub_file(weights, config), [weights]
            info = dict(weights_format="torch-hub")
        else:
            raise EncoderError(f"encoder weights {weights}: no such file or folder")
        info |= dict(
            weights=str(weights), weights_sha256=sha256_files(files), random_init=False, seed=None
        )
    model.eval().requires_grad_(False)
    name = _size_of(model.config)
    info |= dict(size=name, name=f"dinov3-{name or 'custom'}", view_dim=model.config.hidden_size)
    return model, info


def _load_hf_folder(folder: Path) -> tuple[DINOv3ViTModel, list[Path]]:
    if not (folder / "config.json").is_file():
        raise EncoderError(
            f"encoder weights {folder}: not a Hugging Face model folder (no config.json)"
        )
    files = sorted(
        p
        for p in folder.iterdir()
        if p.suffix in (".safetensors", ".bin") or p.name == "config.json"
    )
    try:
        model = DINOv3ViTModel.from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError) as e:
        raise EncoderError(f"encoder weights {folder}: transformers cannot load it ({e})") from e
    if model.config.model_type != "dinov3_vit":
        raise EncoderError(
            f"encoder weights {folder}: a {model.config.model_type} model, not dinov3_vit"
        )
    return model, files


def _load_hub_file(path: Path, config: DINOv3ViTConfig) -> DINOv3ViTModel:
    try:
        hub = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises pickle, zip and runtime errors for a bad file
        raise EncoderError(f"encoder weights {path}: not a torch checkpoint ({e})") from e
    if isinstance(hub, dict) and "model" in hub and isinstance(hub["model"], dict):
        hub = hub["model"]  # a training checkpoint wraps the weights
    if "cls_token" in hub and hub["cls_token"].shape[-1] != config.hidden_size:
        raise EncoderError(
            f"encoder weights {path}: width {hub['cls_token'].shape[-1]}, but the size asks for "
            f"{config.hidden_size} (pass the matching --encoder-size)"
        )
    if "storage_tokens" in hub:
        config = copy.deepcopy(config)
        config.num_register_tokens = hub["storage_tokens"].shape[1]
    model = DINOv3ViTModel(config)
    try:
        state = hub_to_hf(hub, config)
        model.load_state_dict(state, strict=True)
    except (ValueError, RuntimeError, KeyError) as e:
        raise EncoderError(f"encoder weights {path}: {e}") from e
    return model
