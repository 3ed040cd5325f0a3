"""The jitted training program: one code path for a single run and for a sweep.

`make_train(cfg, data)` closes over everything that fixes shapes (model, `seq_len`, batch,
steps per epoch, validation size) and returns pure functions of `(state, hparams, data)`:

- `init(hparams) -> state`
- `epoch(state, hparams, data) -> (state, metrics)`: the labels for this member's label settings,
  the sampler's distribution, every step of the epoch under `lax.scan`, then validation.

The swept values live in `HParams`, a small pytree; a single run is a sweep of one member
(`vfjax.run` vmaps these functions over a leading member axis in both cases).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from vfjax import labels as L
from vfjax.config import Config, shape_index
from vfjax.data import EVAL_CHUNK, TrainData, features_for, row_labels
from vfjax.data import n_train_rows as count_train_rows
from vfjax.losses import bce_with_logits, bin_loss, mc_loss
from vfjax.model import ValueFormer, inference_config, init_params, seed_keys
from vfjax.ops import full_precision, training_config
from vfjax.sampler import row_probabilities, sample_rows
from vfjax.windows import shared_windows, window_rows


@flax.struct.dataclass
class HParams:
    """The values a sweep varies (each a scalar array; stacked along a member axis in a sweep).

    The fields other than `labels` default to `cfg.train`'s fields of the same names; `labels`
    holds every `LabelParams` field. `FIELDS` names them all, once: what a sweep member may set
    and what a run records of each member (`member_records`).
    """

    seed: jax.Array  # int32
    lr: jax.Array
    weight_decay: jax.Array
    w_fail: jax.Array
    beta: jax.Array
    takeover_share: jax.Array
    labels: L.LabelParams

    @classmethod
    def from_config(cls, cfg: Config, **values) -> HParams:
        """The configuration's values with `values` replacing some, by name: any of `FIELDS`
        (a label setting by its LabelParams name), or `labels`, a whole LabelParams."""
        unknown = set(values) - set(FIELDS) - {"labels"}
        if unknown:
            raise ValueError(
                f"unknown hyperparameter(s) {sorted(unknown)} (known: {', '.join(FIELDS)})"
            )
        label_values = {k: v for k, v in values.items() if k in LABEL_FIELDS}
        if "labels" in values and label_values:
            raise ValueError(f"labels= and label values {sorted(label_values)} given together")
        labels = (
            values["labels"]
            if "labels" in values
            else L.LabelParams.from_config(cfg.labels, **label_values)
        )
        own = {
            name: jnp.asarray(
                values.get(name, getattr(cfg.train, name)),
                jnp.int32 if name == "seed" else jnp.float32,
            )
            for name in TRAIN_FIELDS
        }
        return cls(**own, labels=labels)


TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(HParams) if f.name != "labels")
LABEL_FIELDS = tuple(f.name for f in dataclasses.fields(L.LabelParams))
FIELDS = TRAIN_FIELDS + LABEL_FIELDS
# A field's name in a run's per-member record (assets.json "members", read by evaluation's
# reports): the label shape is `label_shape` there, every other field keeps its name.
RECORD_NAMES = {name: "label_shape" if name == "shape" else name for name in FIELDS}


def member_records(members: HParams) -> list[dict[str, Any]]:
    """One dict per member of the stacked `members`: every field by its record name, as plain
    Python values (the label shape as its index)."""
    values = {name: getattr(members, name) for name in TRAIN_FIELDS}
    values |= {name: getattr(members.labels, name) for name in LABEL_FIELDS}
    flat = {RECORD_NAMES[k]: np.asarray(v).tolist() for k, v in values.items()}
    n = len(flat["seed"])
    return [{k: v[i] for k, v in flat.items()} for i in range(n)]


def stack_members(members: list[HParams]) -> HParams:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *members)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32, optimizer steps taken
    params: Any
    opt_state: Any
    # The member's training key as its raw data, uint32[2] (`jax.random.key_data`: what the
    # checkpoints hold); step keys are fold_in(wrap_key_data(key), step).
    key: jax.Array


@dataclass(frozen=True)
class Trainer:
    init: Any
    epoch: Any
    evaluate: Any
    sample_batch: Any  # (data, cdf, key) -> (model inputs, label rows): what a step gathers
    steps_per_epoch: int
    n_val: int
    projects_store: bool = False  # each step projects every store row once (`make_train`)


def sampling_probabilities(
    data: TrainData, hp: HParams, share_of: str = "takeover-frames"
) -> jax.Array:
    """The grouped balanced sampler's row probabilities for one member (`row_probabilities`).

    The takeover share applies only where the labels use takeovers (paper-hil); elsewhere a
    takeover frame is sampled as any other frame of its group. `share_of`
    (`train.takeover_share_of`): "takeover-frames" caps the flagged rows' mass at
    `hp.takeover_share`; "hil-episodes" gives every row of an episode with a takeover exactly
    that share."""
    takeover = data.takeover
    if share_of == "hil-episodes":  # an episode's rows share first_row: a segment maximum
        n = takeover.shape[0]
        any_flag = jax.ops.segment_max(takeover.astype(jnp.int32), data.first_row, num_segments=n)
        takeover = any_flag[data.first_row] > 0
    takeover = takeover & hp.labels.use_takeovers
    return row_probabilities(
        data.group,
        data.is_train,
        takeover,
        hp.takeover_share,
        exact=share_of == "hil-episodes",
    )


def _schedule(cfg: Config, steps_per_epoch: int):
    """Linear warm-up over `warmup_epochs`, then cosine to zero at `max_epochs` (unit peak)."""
    t = cfg.train
    total = t.max_epochs * steps_per_epoch
    warmup = t.warmup_epochs * steps_per_epoch
    if warmup == 0:
        return optax.cosine_decay_schedule(1.0, total)
    return optax.warmup_cosine_decay_schedule(0.0, 1.0, warmup, total, end_value=0.0)


def _optimizer(cfg: Config, hp: HParams, steps_per_epoch: int) -> optax.GradientTransformation:
    # Built inside the traced function so that lr and weight decay may be traced sweep values;
    # the optimizer state's structure does not depend on them.
    schedule = _schedule(cfg, steps_per_epoch)
    return optax.adamw(lambda step: hp.lr * schedule(step), weight_decay=hp.weight_decay)


def make_train(
    cfg: Config,
    data: TrainData,
    n_train_rows: int | None = None,
    project_store: bool | None = None,
) -> Trainer:
    """The training program for `data`: an epoch is as many steps as `n_train_rows` (by
    default the data's training rows) fill batches. Training runs in `model.matmul` (auto
    resolved), validation in float32 (`inference_config`).

    `project_store` (None: when the store has fewer rows than a batch has window samples,
    B x S): each step projects every row of the store once and the windows read the
    projections (the model's `frame_index`), instead of projecting the B x S samples of the
    gathered windows, most of which repeat the same rows. The same windows, labels and dropout
    draws; the vision projection's forward and weight-gradient matmuls shrink from B x S rows
    to the store's (on the demo's 1,832-row store: 4,096 -> 1,832, 31 % of a step's FLOPs at
    6 x 1280 features). Only float rounding differs (tests/test_train.py)."""
    cfg, _ = training_config(cfg)
    model = ValueFormer(cfg.model)
    infer_cfg = inference_config(cfg.model)
    infer = ValueFormer(infer_cfg)
    B, S = cfg.train.batch_size, cfg.model.seq_len
    if n_train_rows is None:
        n_train_rows = count_train_rows(data)
    steps_per_epoch = max(1, -(-n_train_rows // B))
    n_val = int(data.val_rows.shape[0])
    clip = cfg.train.pos_weight_clip
    mc_weight = cfg.train.mc_weight
    select_on = cfg.train.select_on
    K = cfg.train.windows_per_draw
    if project_store is None:
        project_store = int(data.features.shape[0]) < B * S
    project_store = bool(project_store) and K == 1

    def gather(data: TrainData, rows: jax.Array, model_cfg=cfg.model):
        win = window_rows(rows, data.first_row[rows], S)  # [B, S]
        return features_for(data.features[win], model_cfg), data.state[win], data.time[win]

    def sample_batch(data: TrainData, cdf: jax.Array, key: jax.Array):
        """((features, frame index or None, state, time), label rows) of one training batch."""
        if K == 1:
            rows = sample_rows(key, cdf, B)
            if project_store:
                win = window_rows(rows, data.first_row[rows], S)  # [B, S] store rows
                feats = features_for(data.features, cfg.model)
                return (feats, win, data.state[win], data.time[win]), rows
            feats, state, tfeat = gather(data, rows)
            return (feats, None, state, tfeat), rows
        draws = sample_rows(key, cdf, B // K)
        frames, index, ends = shared_windows(
            draws, data.first_row[draws], data.last_row[draws], S, K
        )
        win = window_rows(ends, data.first_row[ends], S)
        feats = features_for(data.features[frames], cfg.model)
        return (feats, index, data.state[win], data.time[win]), ends

    def init(hp: HParams) -> TrainState:
        k_init, k_train = seed_keys(hp.seed)
        params = init_params(cfg.model, k_init)
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=_optimizer(cfg, hp, steps_per_epoch).init(params),
            key=jax.random.key_data(k_train),
        )

    def loss_fn(params, batch, key, hp: HParams):
        feats, index, state, tfeat, lab = batch
        v_mc, v_bin = model.apply(
            {"params": params},
            feats,
            state,
            tfeat,
            train=True,
            frame_index=index,
            rngs={"dropout": key},
        )
        l_mc = mc_loss(v_mc, lab.v_mc, lab.weight, hp.w_fail)
        l_bin = bin_loss(v_bin, lab.v_bin, lab.bin_mask, clip)
        # train.mc_weight is static: at its default (1) the program is the paper's L_mc +
        # beta L_bin exactly; at 0 (the binary-only ablation) L_mc is left out of the loss
        # (computed for the record only), so V_mc's head gets no gradient.
        weighted = l_mc if mc_weight == 1.0 else 0.0 if mc_weight == 0.0 else mc_weight * l_mc
        return weighted + hp.beta * l_bin, (l_mc, l_bin)

    def epoch(state: TrainState, hp: HParams, data: TrainData):
        labels = row_labels(data, hp.labels)
        p = sampling_probabilities(data, hp, cfg.train.takeover_share_of)
        cdf = jnp.cumsum(p)
        tx = _optimizer(cfg, hp, steps_per_epoch)

        def step(state: TrainState, _):
            key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)
            k_sample, k_drop = jax.random.split(key)
            inputs, rows = sample_batch(data, cdf, k_sample)
            batch = (*inputs, jax.tree.map(lambda x: x[rows], labels))
            (loss, (l_mc, l_bin)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                state.params, batch, k_drop, hp
            )
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
            state = state.replace(
                step=state.step + 1,
                params=optax.apply_updates(state.params, updates),
                opt_state=opt_state,
            )
            return state, (loss, l_mc, l_bin)

        state, (loss, l_mc, l_bin) = jax.lax.scan(step, state, None, length=steps_per_epoch)
        metrics = {"loss": loss.mean(), "loss_mc": l_mc.mean(), "loss_bin": l_bin.mean()}
        metrics.update(evaluate(state.params, hp, data, labels))
        return state, metrics

    def evaluate(params, hp: HParams, data: TrainData, labels: L.Labels | None = None):
        """Validation metrics over every validation row (windows ending there), in float32."""
        if labels is None:
            labels = row_labels(data, hp.labels)
        rows = data.val_rows.reshape(-1, EVAL_CHUNK)

        def chunk(_, r):
            feats, state, tfeat = gather(data, r, infer_cfg)
            with full_precision():
                v_mc, v_bin = infer.apply({"params": params}, feats, state, tfeat)
            return None, (v_mc, v_bin)

        _, (v_mc, v_bin) = jax.lax.scan(chunk, None, rows)
        v_mc, v_bin = v_mc.reshape(-1), v_bin.reshape(-1)
        lab = jax.tree.map(lambda x: x[data.val_rows], labels)
        valid = data.val_valid.astype(jnp.float32)
        n = jnp.maximum(valid.sum(), 1.0)
        err = jax.nn.sigmoid(v_mc) - lab.v_mc
        bin_mask = lab.bin_mask * valid
        out = {
            "val_mse": jnp.sum(valid * err**2) / n,
            "val_mae": jnp.sum(valid * jnp.abs(err)) / n,
            "val_loss_mc": jnp.sum(valid * bce_with_logits(v_mc, lab.v_mc)) / n,
            "val_loss_bin": bin_loss(v_bin, lab.v_bin, bin_mask, clip),
        }
        if select_on == "val_mse_mc_smooth":  # static: other runs compile the program as before
            smooth = jnp.full_like(hp.labels.shape, shape_index("mc-smooth"))
            mc_smooth = hp.labels.replace(shape=smooth)
            ref = row_labels(data, mc_smooth).v_mc[data.val_rows]
            out["val_mse_mc_smooth"] = jnp.sum(valid * (jax.nn.sigmoid(v_mc) - ref) ** 2) / n
        return out

    return Trainer(
        init=init,
        epoch=epoch,
        evaluate=evaluate,
        sample_batch=sample_batch,
        steps_per_epoch=steps_per_epoch,
        projects_store=project_store,
        n_val=n_val,
    )
