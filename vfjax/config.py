"""Frozen, validated configuration and the registry of named configurations.

Static settings (shapes, counts, file layout) live here; values that a sweep varies are copied
into small pytrees (e.g. `vfjax.labels.LabelParams.from_config`) so that changing them never
recompiles. A leaf module: it imports nothing of vfjax, so `vf config` answers without jax.
Each field's comment is its documentation; `vf config show NAME` prints a whole configuration.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from vfjax.formats.errors import VfError

# The label shapes, in the order that is part of the contract: a shape's index is what sweeps
# trace and checkpoints record. `vfjax.labels.SHAPES` maps each name to its function (and checks
# at import that its keys are these, in this order). The last is the naive baseline.
SHAPE_NAMES: tuple[str, ...] = (
    "mc-smooth",
    "outcome-scaled",
    "cliff",
    "c-linear",
    "c-late",
    "flat-zero",
)
# The five shapes of the paper's labeling-scheme comparison (Table III), without the baseline.
ABLATION_SHAPES: tuple[str, ...] = SHAPE_NAMES[:5]


def shape_index(name: str) -> int:
    """The traced index of a shape name, with a 'did you mean' for typos (no jax needed)."""
    if name in SHAPE_NAMES:
        return SHAPE_NAMES.index(name)
    close = difflib.get_close_matches(name, SHAPE_NAMES, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ConfigError(f"unknown label shape {name!r} (known: {', '.join(SHAPE_NAMES)}){hint}")


class ConfigError(VfError):
    """A configuration, an override or a name that is not valid; the message says which."""


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class LabelConfig:
    """The per-frame targets (paper: stage-aware labels, the sharp target, takeovers)."""

    shape: str = "mc-smooth"  # failure shape of V_mc: one of SHAPE_NAMES
    gamma: float = 0.99  # horizon discount per sample (paper: 0.99 in all experiments)
    rho: float = 0.25  # C-late: share of the pre-failure window that diverges (paper: 0.25)
    vbin_route: str = "single-point"  # V_bin from "single-point" t_fail or mistake "intervals"
    # What the second head learns: "frames", the per-frame V_bin of the dual head (the paper's
    # reported configuration), or "episode", the episode's success / failure flag at every
    # frame (the auxiliary classifier of the paper's earlier single-head recipe, Table III's).
    bin_target: str = "frames"
    # Learn from the dataset's takeover flag (intervention-derived segments, their sampling
    # cap): the paper's manual + intervention recipe only (paper-hil), so off by default.
    use_takeovers: bool = False
    lead_s: float = 1.5  # lambda: takeover V_bin target starts this much before the flag
    ambiguous_s: float = 5.0  # run-up before a takeover left out of the binary loss
    takeover_weight: float = 0.5  # V_mc regression weight on takeover frames (paper: 0.5)
    takeover_severity: float = 0.5  # depth of the V_mc dip over a takeover (paper: unstated)
    dip_ramp_s: float = 1.0  # trapezoid ramp at each end of a dipped interval

    def __post_init__(self):
        _check(self.shape in SHAPE_NAMES, f"labels.shape {self.shape!r} not in {SHAPE_NAMES}")
        _check(0.0 < self.gamma < 1.0, f"labels.gamma must be in (0, 1), got {self.gamma}")
        _check(0.0 < self.rho <= 1.0, f"labels.rho must be in (0, 1], got {self.rho}")
        _check(
            self.vbin_route in ("single-point", "intervals"),
            f"labels.vbin_route must be 'single-point' or 'intervals', got {self.vbin_route!r}",
        )
        _check(
            self.bin_target in ("frames", "episode"),
            f"labels.bin_target must be 'frames' or 'episode', got {self.bin_target!r}",
        )
        _check(self.lead_s >= 0.0, f"labels.lead_s must be >= 0, got {self.lead_s}")
        _check(
            self.ambiguous_s >= self.lead_s,
            f"labels.ambiguous_s ({self.ambiguous_s}) must be >= labels.lead_s ({self.lead_s})",
        )
        _check(0.0 <= self.takeover_weight, "labels.takeover_weight must be >= 0")
        _check(0.0 <= self.takeover_severity <= 1.0, "labels.takeover_severity must be in [0, 1]")
        _check(self.dip_ramp_s >= 0.0, "labels.dip_ramp_s must be >= 0")


MATMULS = ("auto", "float32", "bfloat16")  # model.matmul's values
TAKEOVER_SHARES_OF = ("takeover-frames", "hil-episodes")  # train.takeover_share_of's values
# train.select_on's values: V_mc's validation MSE on the member's own target, the V_bin head's
# validation BCE, or V_mc's validation MSE on the MC-smooth target whatever the member's label
# shape (the paper's Table III: "the best validation MSE on the original target").
SELECT_ON = ("val_mse", "val_loss_bin", "val_mse_mc_smooth")
# What `model.matmul=auto` picks on this machine, when set (float32 or bfloat16): for a user who
# wants one precision on every machine, and for the tests, whose tolerances must not depend on
# which CPU runs them (`vfjax.ops.machine_matmul`).
MATMUL_ENV = "VFJAX_MATMUL"


def matmul_env() -> str | None:
    """`VFJAX_MATMUL`'s value (None when unset), refused unless float32 or bfloat16; the
    commands check it before they read any data."""
    import os

    env = os.environ.get(MATMUL_ENV, "").strip()
    if not env:
        return None
    _check(env in MATMULS[1:], f"{MATMUL_ENV} must be float32 or bfloat16, got {env!r}")
    return env


@dataclass(frozen=True)
class ModelConfig:
    """ValueFormer's shape (paper: architecture section and Table I)."""

    n_views: int = 6  # views per frame: 3 cameras + 3 gripper ROIs
    view_dim: int = 1024  # CLS width of the frozen encoder (DINOv3 ViT-L/16: 1024)
    state_dim: int = 14  # joint state (bimanual, 7 per arm)
    d_model: int = 256
    n_layers: int = 2
    n_heads: int = 4
    seq_len: int = 16  # causal window in samples (16 x 0.5 s = 8 s)
    dropout: float = 0.2  # in the transformer body
    bin_dropout: float = 0.4  # on the path that feeds the V_bin head
    time_features: str = "paper"  # "paper" (seconds, fraction), "seconds", "horizon"
    nominal_horizon_s: float = 75.0  # the fraction's denominator for time_features="horizon"
    # Training's Dense-layer matmuls: "float32", "bfloat16" (bf16 inputs with float32
    # accumulation in the forward and backward passes; parameters and activations stay float32)
    # or "auto": bfloat16 where the hardware has fast bf16 matmuls (GPUs from Ampere on, TPUs,
    # CPUs with amx_bf16 or avx512_bf16), float32 elsewhere (`vfjax.ops.pick_matmul`; a run
    # records its pick). Validation, prediction, evaluation and export always run in float32,
    # the served twin's precision, whatever the model trained in.
    matmul: str = "auto"
    # Dropout's random draws: 8 (one byte per decision, four from each threefry word: the rate is
    # rounded to k / 256, 0.2 -> 0.1992; about five times cheaper) or 32 (flax's float32
    # Bernoulli, the exact rate). docs/benchmarks.md has the measurement.
    dropout_bits: int = 8

    def __post_init__(self):
        for name in ("n_views", "view_dim", "state_dim", "d_model", "n_layers", "n_heads"):
            _check(getattr(self, name) >= 1, f"model.{name} must be >= 1")
        _check(self.seq_len >= 1, f"model.seq_len must be >= 1, got {self.seq_len}")
        _check(
            self.d_model % self.n_heads == 0,
            f"model.d_model ({self.d_model}) must be divisible by model.n_heads ({self.n_heads})",
        )
        _check(0.0 <= self.dropout < 1.0, "model.dropout must be in [0, 1)")
        _check(0.0 <= self.bin_dropout < 1.0, "model.bin_dropout must be in [0, 1)")
        _check(
            self.time_features in ("paper", "seconds", "horizon"),
            f"model.time_features must be paper, seconds or horizon, got {self.time_features!r}",
        )
        _check(self.nominal_horizon_s > 0.0, "model.nominal_horizon_s must be > 0")
        _check(
            self.matmul in MATMULS,
            f"model.matmul must be auto, float32 or bfloat16, got {self.matmul!r}",
        )
        _check(self.dropout_bits in (8, 32), "model.dropout_bits must be 8 or 32")


@dataclass(frozen=True)
class TrainConfig:
    """The training objective and optimiser (paper: training objective section)."""

    lr: float = 1e-4  # AdamW peak learning rate
    weight_decay: float = 0.05
    warmup_epochs: int = 5  # linear warm-up, then cosine to zero
    batch_size: int = 256
    max_epochs: int = 100
    patience: int = 15  # early stopping on the validation figure train.select_on names
    w_fail: float = 1.0  # BCE up-weight of frames whose V_mc target is 0
    beta: float = 1.0  # weight of the V_bin loss
    # Weight of the V_mc loss: 1 is the paper's L = L_mc + beta L_bin; 0 is its binary-only
    # ablation (V_bin alone: the V_mc head is left untrained and its output means nothing).
    mc_weight: float = 1.0
    # The validation figure that picks each member's kept checkpoint and drives early stopping:
    # "val_mse" (V_mc's MSE on its own target, the paper's), "val_loss_bin" (the V_bin head's
    # BCE on the validation rows, for a run that does not learn V_mc) or "val_mse_mc_smooth"
    # (V_mc's MSE on the MC-smooth target, whatever the member's label shape: the label-shape
    # ablation's selection).
    select_on: str = "val_mse"
    pos_weight_clip: tuple[float, float] = (0.1, 10.0)  # alpha_+ = clip(n_0 / n_1, lo, hi)
    takeover_share: float = 0.2  # the sampler's mass for takeovers, read per takeover_share_of
    # What takeover_share measures (only where labels.use_takeovers is on):
    # "takeover-frames" caps the flagged frames' share of the mass (below the cap they keep what
    # the groups give them); "hil-episodes" gives the rows of every episode with a takeover (a
    # human-in-the-loop episode) exactly that share, the paper's intervention share.
    takeover_share_of: str = "takeover-frames"
    val_fraction: float = 0.15  # share of episodes held out for validation (by episode)
    seed: int = 0
    # How one program steps the members of a sweep: "vmap" (all at once; fills a GPU), "map"
    # (one after another inside the same compiled program; on a CPU one member already fills
    # the cores, and batched matmuls are slower), "auto" (map on a single CPU device, else vmap).
    members: str = "auto"
    # Windows per sampler draw. 1: the paper's sampler, every window of a batch drawn on its
    # own. K > 1: each draw is a window end r and the batch holds the K consecutive windows
    # ending at r..r+K-1 (wrapping to the episode's start past its end), batch_size / K draws
    # a step; the K windows share S + K - 1 frames, so the vision projection, half the model's
    # FLOPs, runs on those frames once instead of K * S times. The groups keep their shares,
    # but the ends after r follow the episode, not the sampler's weights within it: the
    # takeover cap holds only for the drawn ends. docs/training.md has what it costs and saves.
    windows_per_draw: int = 1

    def __post_init__(self):
        _check(self.lr > 0.0, "train.lr must be > 0")
        _check(self.windows_per_draw >= 1, "train.windows_per_draw must be >= 1")
        _check(
            self.batch_size % self.windows_per_draw == 0,
            f"train.batch_size ({self.batch_size}) must be a multiple of train.windows_per_draw "
            f"({self.windows_per_draw})",
        )
        _check(self.members in ("auto", "vmap", "map"), "train.members must be auto, vmap or map")
        _check(self.weight_decay >= 0.0, "train.weight_decay must be >= 0")
        _check(self.batch_size >= 1, "train.batch_size must be >= 1")
        _check(self.max_epochs >= 1, "train.max_epochs must be >= 1")
        _check(0 <= self.warmup_epochs < self.max_epochs, "train.warmup_epochs < max_epochs")
        _check(self.patience >= 1, "train.patience must be >= 1")
        _check(self.w_fail >= 0.0 and self.beta >= 0.0, "train.w_fail and beta must be >= 0")
        _check(self.mc_weight >= 0.0, "train.mc_weight must be >= 0")
        _check(
            self.mc_weight > 0.0 or self.beta > 0.0,
            "train.mc_weight and train.beta are both 0: the run would learn nothing",
        )
        _check(
            self.select_on in SELECT_ON,
            f"train.select_on must be one of {', '.join(SELECT_ON)}, got {self.select_on!r}",
        )
        _check(
            self.mc_weight > 0.0 or self.select_on == "val_loss_bin",
            "train.mc_weight=0 leaves V_mc untrained, so its validation MSE cannot choose the "
            "checkpoint: set train.select_on=val_loss_bin (or use --config paper-binary-only)",
        )
        lo, hi = self.pos_weight_clip
        _check(0.0 < lo <= hi, "train.pos_weight_clip must be 0 < lo <= hi")
        _check(0.0 <= self.takeover_share <= 1.0, "train.takeover_share must be in [0, 1]")
        _check(
            self.takeover_share_of in TAKEOVER_SHARES_OF,
            f"train.takeover_share_of must be one of {', '.join(TAKEOVER_SHARES_OF)}, "
            f"got {self.takeover_share_of!r}",
        )
        _check(0.0 < self.val_fraction < 1.0, "train.val_fraction must be in (0, 1)")


@dataclass(frozen=True)
class DataConfig:
    """How samples are drawn from episodes (paper: every 15 frames at 30 fps)."""

    stride_s: float = 0.5  # seconds between samples
    task: str = "sandwich"  # stage vocabulary for free-text reasons (vfjax.formats.stages.TASKS)

    def __post_init__(self):
        _check(self.stride_s > 0.0, f"data.stride_s must be > 0, got {self.stride_s}")


@dataclass(frozen=True)
class Config:
    name: str
    description: str
    labels: LabelConfig = field(default_factory=LabelConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def config_from_dict(d: dict[str, Any]) -> Config:
    """The inverse of `Config.to_dict` (a run's `config.json`); validates like any config."""
    sections = {
        "labels": LabelConfig,
        "model": ModelConfig,
        "train": TrainConfig,
        "data": DataConfig,
    }
    fields = {}
    for name, kind in sections.items():
        raw = dict(d.get(name, {}))
        known = {f.name for f in dataclasses.fields(kind)}
        unknown = sorted(set(raw) - known)
        _check(not unknown, f"config section {name!r} has unknown field(s) {unknown}")
        for f in dataclasses.fields(kind):  # JSON turns tuples into lists
            if isinstance(raw.get(f.name), list):
                raw[f.name] = tuple(raw[f.name])
        if name == "model" and name in d and "matmul" not in raw:
            raw["matmul"] = "float32"  # a run from before the field: it trained in float32
        fields[name] = kind(**raw)
    return Config(name=d["name"], description=d.get("description", ""), **fields)


def override(cfg: Config, assignments: list[str]) -> Config:
    """Apply `section.field=value` assignments (values parsed to the field's type).

    All assignments are applied before any section is validated, so their order never matters
    (`labels.lead_s=6 labels.ambiguous_s=8` works either way round); a later assignment of the
    same field wins.
    """
    sections = {name: dataclasses.asdict(getattr(cfg, name)) for name in _SECTIONS}
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        section, _, name = key.strip().partition(".")
        _check(
            bool(sep and name),
            f"--set {assignment!r} is not of the form section.field=value (e.g. train.lr=3e-4)",
        )
        _check(
            section in _SECTIONS,
            f"--set {assignment!r}: no section {section!r} (sections: {', '.join(_SECTIONS)})",
        )
        kind = type(getattr(cfg, section))
        fields = [f.name for f in dataclasses.fields(kind)]
        if name not in fields:
            close = difflib.get_close_matches(name, fields, n=1)
            hint = f"; did you mean {section}.{close[0]}?" if close else ""
            raise ConfigError(
                f"--set {assignment!r}: {section} has no field {name!r}{hint} "
                f"(fields: {', '.join(fields)})"
            )
        hints = typing.get_type_hints(kind)
        sections[section][name] = _parse(raw.strip(), hints[name], assignment)
    built = {}
    for section in _SECTIONS:
        kind = type(getattr(cfg, section))
        try:
            built[section] = kind(**sections[section])
        except ConfigError as e:
            raise ConfigError(f"--set: {e}") from None
    return dataclasses.replace(cfg, **built)


_SECTIONS = ("labels", "model", "train", "data")


def _parse(raw: str, kind: Any, assignment: str) -> Any:
    what = {bool: "true or false", int: "an integer", float: "a finite number"}
    try:
        if kind is bool:
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1")
        if kind is int:
            return int(raw)
        if kind is float:
            value = float(raw)
            if not math.isfinite(value):
                raise ValueError(raw)
            return value
        if typing.get_origin(kind) is tuple:
            n = len(typing.get_args(kind))
            what[kind] = f"{n} numbers, e.g. {','.join(['0.1', '10'][:n])}"
            values = tuple(float(x) for x in raw.strip("()").split(","))
            if len(values) != n or not all(map(math.isfinite, values)):
                raise ValueError(raw)
            return values
        return raw
    except ValueError:
        raise ConfigError(
            f"--set {assignment!r}: {raw!r} is not {what.get(kind, f'a valid {kind}')}"
        ) from None


# ------------------------------------------------------------------------------ the registry

CONFIGS: dict[str, Config] = {}


def register(cfg: Config) -> Config:
    _check(cfg.name not in CONFIGS, f"configuration {cfg.name!r} registered twice")
    CONFIGS[cfg.name] = cfg
    return cfg


def get_config(name: str) -> Config:
    if name in CONFIGS:
        return CONFIGS[name]
    close = difflib.get_close_matches(name, CONFIGS, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ConfigError(f"unknown configuration {name!r} (known: {', '.join(CONFIGS)}){hint}")


register(
    Config(
        name="paper-main",
        description=(
            "The paper's main dual-head configuration (Table I): six views of DINOv3 ViT-L/16 "
            "CLS, d_model 256, 2 layers, 4 heads, seq_len 16, MC-smooth labels, single-point V_bin."
        ),
    )
)
register(
    Config(
        name="paper-live",
        description=(
            "paper-main with time features a live robot can supply: seconds elapsed and t over a "
            "nominal horizon (model.nominal_horizon_s: set it to your episodes' time limit) in "
            "place of the fraction of the episode, whose length is known only afterwards."
        ),
        model=ModelConfig(time_features="horizon"),
    )
)
register(
    Config(
        name="paper-label-ablation",
        description=(
            "The legacy single-head recipe of the labeling-scheme comparison (Table III): four "
            "views (3 cameras + cam_high ROI), a 32-sample window, the second head an "
            "episode-level success / failure classifier (labels.bin_target=episode) at beta "
            "0.1; sweep labels.shape over the five shapes."
        ),
        labels=LabelConfig(bin_target="episode"),
        model=ModelConfig(n_views=4, seq_len=32),
        train=TrainConfig(beta=0.1),
    )
)
register(
    Config(
        name="label-ablation-dual",
        description=(
            "The labeling-scheme comparison under the dual-head recipe (not the paper's: its "
            "follow-up): paper-label-ablation's four views and 32-sample window with the "
            "per-frame V_bin head at beta 1."
        ),
        model=ModelConfig(n_views=4, seq_len=32),
    )
)
register(
    Config(
        name="paper-binary-only",
        description=(
            "The paper's binary-only ablation as we read it: V_bin alone, from the segment "
            "labels (mistake intervals, labels.vbin_route=intervals), no L_mc (train.mc_weight"
            "=0); checkpoints and early stopping on the V_bin head's validation loss (train."
            "select_on=val_loss_bin: ours, V_mc's MSE being no criterion without L_mc). Its "
            "V_mc output is untrained: read p_fail only."
        ),
        labels=LabelConfig(vbin_route="intervals"),
        train=TrainConfig(mc_weight=0.0, select_on="val_loss_bin"),
    )
)
register(
    Config(
        name="paper-hil",
        description=(
            "Manual + intervention supervision (Table IV): V_bin from mistake intervals plus "
            "takeover segments; the episodes with takeovers get 20 % of the sampler's mass "
            "(the paper's intervention share)."
        ),
        labels=LabelConfig(vbin_route="intervals", use_takeovers=True),
        train=TrainConfig(takeover_share_of="hil-episodes"),
    )
)
register(
    Config(
        name="sim-aloha",
        description=(
            "The simulated ALOHA benchmark: three cameras + three gripper ROIs of a small "
            "DINOv3 (384-dim CLS), 4 task stages, V_bin from intervals and takeovers."
        ),
        labels=LabelConfig(vbin_route="intervals", use_takeovers=True),
        model=ModelConfig(view_dim=384),
        data=DataConfig(task="transfer-cube"),
    )
)
register(
    Config(
        name="tiny",
        description="A miniature for tests and smoke runs: 2 views of 32 dims, d_model 32, 1 layer.",
        model=ModelConfig(n_views=2, view_dim=32, d_model=32, n_layers=1, n_heads=2, seq_len=8),
        train=TrainConfig(batch_size=32, max_epochs=3, warmup_epochs=1, patience=2),
    )
)
