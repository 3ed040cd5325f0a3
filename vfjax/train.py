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

from dataclasses import dataclass
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from vfjax import labels as L
from vfjax.config import Config
from vfjax.data import EVAL_CHUNK, TrainData, features_for, row_labels
from vfjax.losses import bce_with_logits, bin_loss, mc_loss
from vfjax.model import ValueFormer, init_params
from vfjax.sampler import row_probabilities, sample_rows
from vfjax.windows import shared_windows, window_rows


@flax.struct.dataclass
class HParams:
    """The values a sweep varies (each a scalar array; stacked along a member axis in a sweep)."""

    seed: jax.Array  # int32
    lr: jax.Array
    weight_decay: jax.Array
    w_fail: jax.Array
    beta: jax.Array
    takeover_share: jax.Array
    labels: L.LabelParams

    @classmethod
    def from_config(cls, cfg: Config, **overrides) -> HParams:
        t = cfg.train
        values = dict(
            seed=t.seed,
            lr=t.lr,
            weight_decay=t.weight_decay,
            w_fail=t.w_fail,
            beta=t.beta,
            takeover_share=t.takeover_share,
        )
        values.update({k: v for k, v in overrides.items() if k != "labels"})
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(
            seed=jnp.asarray(values["seed"], jnp.int32),
            lr=f32(values["lr"]),
            weight_decay=f32(values["weight_decay"]),
            w_fail=f32(values["w_fail"]),
            beta=f32(values["beta"]),
            takeover_share=f32(values["takeover_share"]),
            labels=overrides.get("labels", L.LabelParams.from_config(cfg.labels)),
        )


def stack_members(members: list[HParams]) -> HParams:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *members)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32, optimizer steps taken
    params: Any
    opt_state: Any
    key: jax.Array  # uint32[2]: the member's training key; step keys are fold_in(key, step)


@dataclass(frozen=True)
class Trainer:
    init: Any
    epoch: Any
    evaluate: Any
    sample_batch: Any  # (data, cdf, key) -> (model inputs, label rows): what a step gathers
    steps_per_epoch: int
    n_val: int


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


def make_train(cfg: Config, data: TrainData, n_train_rows: int) -> Trainer:
    model = ValueFormer(cfg.model)
    B, S = cfg.train.batch_size, cfg.model.seq_len
    steps_per_epoch = max(1, -(-n_train_rows // B))
    n_val = int(data.val_rows.shape[0])
    clip = cfg.train.pos_weight_clip
    K = cfg.train.windows_per_draw

    def gather(data: TrainData, rows: jax.Array):
        win = window_rows(rows, data.first_row[rows], S)  # [B, S]
        return features_for(data.features[win], cfg.model), data.state[win], data.time[win]

    def sample_batch(data: TrainData, cdf: jax.Array, key: jax.Array):
        """((features, frame index or None, state, time), label rows) of one training batch."""
        if K == 1:
            rows = sample_rows(key, cdf, B)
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
        key = jax.random.PRNGKey(hp.seed)
        k_init, k_train = jax.random.split(key)
        params = init_params(cfg.model, k_init)
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=_optimizer(cfg, hp, steps_per_epoch).init(params),
            key=k_train,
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
        return l_mc + hp.beta * l_bin, (l_mc, l_bin)

    def epoch(state: TrainState, hp: HParams, data: TrainData):
        labels = row_labels(data, hp.labels)
        p = row_probabilities(data.group, data.is_train, data.takeover, hp.takeover_share)
        cdf = jnp.cumsum(p)
        tx = _optimizer(cfg, hp, steps_per_epoch)

        def step(state: TrainState, _):
            k_sample, k_drop = jax.random.split(jax.random.fold_in(state.key, state.step))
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
        """Validation metrics over every validation row (windows ending there)."""
        if labels is None:
            labels = row_labels(data, hp.labels)
        rows = data.val_rows.reshape(-1, EVAL_CHUNK)

        def chunk(_, r):
            feats, state, tfeat = gather(data, r)
            v_mc, v_bin = model.apply({"params": params}, feats, state, tfeat)
            return None, (v_mc, v_bin)

        _, (v_mc, v_bin) = jax.lax.scan(chunk, None, rows)
        v_mc, v_bin = v_mc.reshape(-1), v_bin.reshape(-1)
        lab = jax.tree.map(lambda x: x[data.val_rows], labels)
        valid = data.val_valid.astype(jnp.float32)
        n = jnp.maximum(valid.sum(), 1.0)
        err = jax.nn.sigmoid(v_mc) - lab.v_mc
        bin_mask = lab.bin_mask * valid
        return {
            "val_mse": jnp.sum(valid * err**2) / n,
            "val_mae": jnp.sum(valid * jnp.abs(err)) / n,
            "val_loss_mc": jnp.sum(valid * bce_with_logits(v_mc, lab.v_mc)) / n,
            "val_loss_bin": bin_loss(v_bin, lab.v_bin, bin_mask, clip),
        }

    return Trainer(
        init=init,
        epoch=epoch,
        evaluate=evaluate,
        sample_batch=sample_batch,
        steps_per_epoch=steps_per_epoch,
        n_val=n_val,
    )
