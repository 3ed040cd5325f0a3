"""Export a run's inference parameters for the PyTorch twin: `model.safetensors` + `config.json`.

The files' format (safetensors by hand, the config schema, the reader) is
`vfjax.formats.export`; this module is the JAX core's side of it. Parameter names are `features.model_torch.ValueFormerTorch`'s;
`key_map` is the one explicit map from Flax paths to them, with the transposes spelled out
(Flax's Dense kernel is `[in, out]`, torch's Linear weight `[out, in]`). Key counts and shapes
are asserted on the way out.

An export holds one member of a run (`member`, default 0) or all of them (`ensemble`): a
single member's keys are the twin's own (`vision_proj.weight`); an ensemble's are prefixed
`members.{i}.`, the layout of `features.model_torch.ValueFormerEnsemble`.

`config.json` holds everything the server needs besides weights: the model section of the run's
configuration (architecture, time-feature choice, nominal horizon), the views, the encoder's
record from the feature store, the stride, the state width, the alert threshold (copied from
`RUN/eval/metrics.json` when evaluation wrote one, else 0.5 with `"threshold_source":
"default"`), and the exported members' hyperparameters.

Beside them an export holds what a Hugging Face model repository does: the model card
`README.md` (`model_card`: the Hub's metadata, the encoder it needs, the training data and, when
`vf eval` ran, its metrics as model-index results) and the run's configuration as
`training_config.json`. The frozen encoder is never copied: config.json and the card name it and
its weights' sha256 only. The card is written with `huggingface_hub`'s own `ModelCardData`, so
that the Hub's parser reads back what was written (imported inside the function: importing
this module costs neither jax nor huggingface_hub).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vfjax.formats import atomic
from vfjax.formats.errors import reason
from vfjax.formats.export import (
    CARD_FILE,
    CONFIG_FILE,
    DEFAULT_THRESHOLD,
    EXPORT_FILES,
    FORMAT,
    FORMAT_VERSION,
    TRAINING_CONFIG_FILE,
    TYPE,
    WEIGHTS_FILE,
    ExportError,
    write_safetensors,
)

if TYPE_CHECKING:
    from vfjax.config import ModelConfig

# ------------------------------------------------------------------------------- key map


def key_map(cfg: ModelConfig) -> list[tuple[str, tuple[str, ...], bool]]:
    """`(torch name, Flax path, transpose)` for every parameter of the model, in torch order.

    Dense: kernel `[in, out]` -> weight `[out, in]` (transposed), bias as is. LayerNorm: scale ->
    weight, bias -> bias. The fused attention projection needs no reordering: Flax's `in_proj`
    output is laid out `[3, heads, head_dim]` (q, k, v, then heads), which is torch's
    `in_proj_weight` row order.
    """
    rows: list[tuple[str, tuple[str, ...], bool]] = []

    def dense(torch_name: str, *path: str) -> None:
        rows.append((f"{torch_name}.weight", (*path, "kernel"), True))
        rows.append((f"{torch_name}.bias", (*path, "bias"), False))

    def norm(torch_name: str, *path: str) -> None:
        rows.append((f"{torch_name}.weight", (*path, "scale"), False))
        rows.append((f"{torch_name}.bias", (*path, "bias"), False))

    dense("vision_proj", "vision_proj")
    dense("state_proj", "state_proj")
    dense("time_proj", "time_proj")
    rows.append(("pos_embed", ("pos_embed",), False))
    for i in range(cfg.n_layers):
        f, t = f"layers_{i}", f"layers.{i}"
        rows.append((f"{t}.self_attn.in_proj_weight", (f, "self_attn", "in_proj", "kernel"), True))
        rows.append((f"{t}.self_attn.in_proj_bias", (f, "self_attn", "in_proj", "bias"), False))
        dense(f"{t}.self_attn.out_proj", f, "self_attn", "out_proj")
        dense(f"{t}.linear1", f, "linear1")
        dense(f"{t}.linear2", f, "linear2")
        norm(f"{t}.norm1", f, "norm1")
        norm(f"{t}.norm2", f, "norm2")
    norm("final_norm", "final_norm")
    dense("mc_head.fc0", "mc_head", "fc0")
    norm("mc_head.norm0", "mc_head", "norm0")
    dense("mc_head.fc1", "mc_head", "fc1")
    norm("mc_head.norm1", "mc_head", "norm1")
    dense("mc_head.out", "mc_head", "out")
    dense("bin_head.fc0", "bin_head", "fc0")
    dense("bin_head.out", "bin_head", "out")
    return rows


def torch_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The shape of every parameter of `ValueFormerTorch(cfg)`, computed from the config alone."""
    d, F = cfg.d_model, cfg.n_views * cfg.view_dim
    T = 1 if cfg.time_features == "seconds" else 2
    lin = lambda o, i: {"weight": (o, i), "bias": (o,)}  # noqa: E731
    ln = lambda n: {"weight": (n,), "bias": (n,)}  # noqa: E731
    blocks: dict[str, dict[str, tuple[int, ...]]] = {
        "vision_proj": lin(d, F),
        "state_proj": lin(d, cfg.state_dim),
        "time_proj": lin(d, T),
    }
    for i in range(cfg.n_layers):
        t = f"layers.{i}"
        blocks[f"{t}.self_attn"] = {"in_proj_weight": (3 * d, d), "in_proj_bias": (3 * d,)}
        blocks[f"{t}.self_attn.out_proj"] = lin(d, d)
        blocks[f"{t}.linear1"] = lin(4 * d, d)
        blocks[f"{t}.linear2"] = lin(d, 4 * d)
        blocks[f"{t}.norm1"], blocks[f"{t}.norm2"] = ln(d), ln(d)
    blocks["final_norm"] = ln(d)
    blocks |= {
        "mc_head.fc0": lin(512, d),
        "mc_head.norm0": ln(512),
        "mc_head.fc1": lin(256, 512),
        "mc_head.norm1": ln(256),
        "mc_head.out": lin(1, 256),
        "bin_head.fc0": lin(128, d),
        "bin_head.out": lin(1, 128),
    }
    out = {f"{b}.{k}": s for b, params in blocks.items() for k, s in params.items()}
    out["pos_embed"] = (cfg.seq_len, d)
    return out


def _flatten(tree: Mapping, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out |= _flatten(v, (*prefix, str(k)))
        else:
            out[(*prefix, str(k))] = v
    return out


def flax_to_torch(params: Mapping, cfg: ModelConfig) -> dict[str, np.ndarray]:
    """One member's Flax parameters -> the twin's state dict, as float32 numpy arrays."""
    flat = {p: np.asarray(v) for p, v in _flatten(params).items()}
    rows = key_map(cfg)
    used = {path for _, path, _ in rows}
    missing = sorted("/".join(p) for p in used - set(flat))
    unmapped = sorted("/".join(p) for p in set(flat) - used)
    if missing or unmapped:
        raise ExportError(
            f"the parameters do not match the model config: missing {missing[:5]}, "
            f"unmapped {unmapped[:5]}"
        )
    shapes = torch_shapes(cfg)
    if not len(rows) == len(flat) == len(shapes):
        raise ExportError(
            f"key map has {len(rows)} entries, the parameters {len(flat)}, the twin {len(shapes)}"
        )
    out = {}
    for name, path, transpose in rows:
        a = flat[path]
        a = np.ascontiguousarray(a.T if transpose else a, dtype=np.float32)
        if a.shape != shapes[name]:
            raise ExportError(
                f"{'/'.join(path)} -> {name}: shape {a.shape}, the twin expects {shapes[name]}"
            )
        out[name] = a
    if set(out) != set(shapes):
        raise ExportError(f"exported keys differ from the twin's: {sorted(set(out) ^ set(shapes))}")
    return out


def torch_to_flax(state: Mapping[str, np.ndarray], cfg: ModelConfig) -> dict:
    """The inverse of `flax_to_torch` (for checks): a nested Flax parameter dict."""
    tree: dict = {}
    for name, path, transpose in key_map(cfg):
        node = tree
        for part in path[:-1]:
            node = node.setdefault(part, {})
        a = np.asarray(state[name])
        node[path[-1]] = a.T if transpose else a
    return tree


# ------------------------------------------------------------------------------ export a run


# Beside an export while it is written, and the old one for the moment between the two renames.
WRITING, REPLACED = ".vf-writing", ".vf-replaced"


def _alert(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "eval" / "metrics.json"
    if not path.is_file():
        return {
            "threshold": DEFAULT_THRESHOLD,
            "rule": "default",
            "fpr": None,
            "conformal_threshold": None,
            "sustain_samples": 1,
            "threshold_source": "default",
        }
    try:
        alert = json.loads(path.read_text())["alert"]
        if alert["threshold"] is None:
            # The evaluation had no frame to match the false-alarm rate on (a split without
            # good frames of a scored episode, say): the default threshold, and it says so.
            where = path.relative_to(run_dir)
            return {
                "threshold": DEFAULT_THRESHOLD,
                "rule": "default",
                "fpr": None,
                "conformal_threshold": None,
                "sustain_samples": int(alert.get("sustain_samples", 1)),
                "threshold_source": f"default ({where} matched none: no frame to match on)",
            }
        threshold = float(alert["threshold"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ExportError(f"{path}: no alert threshold in it ({reason(e)})") from e
    if not 0.0 <= threshold <= 1.0:
        raise ExportError(f"{path}: alert threshold {threshold} is not a probability")
    conformal = alert.get("conformal_threshold")
    return {
        "threshold": threshold,
        "rule": alert.get("rule", "matched-fpr"),
        "fpr": alert.get("fpr"),
        "conformal_threshold": None if conformal is None else float(conformal),
        "sustain_samples": int(alert.get("sustain_samples", 1)),
        "threshold_source": str(path.relative_to(run_dir)),
    }


def export_run(
    run_dir: str | Path,
    out: str | Path,
    *,
    member: int = 0,
    ensemble: bool = False,
    force: bool = False,
    datasets: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Write the export (`EXPORT_FILES`) in `out` from the run's best checkpoint.

    `datasets`: the Hub ids of the training data, for the card (default: those of the store's
    LeRobot datasets that sit in lerobot's Hub layout, `$HF_LEROBOT_HOME/ORG/NAME`).
    Returns the exported config.json as a dict.
    """
    from vfjax.formats.store import encoder_provenance
    from vfjax.run import load_best_params
    from vfjax.rundir import CONFIG_FILE as RUN_CONFIG_FILE
    from vfjax.rundir import load_run

    run = load_run(run_dir)
    run_dir, out, cfg, assets = run.run_dir, Path(out), run.cfg, run.assets
    hparams, n_members = run.members, run.n_members
    if ensemble:
        chosen = list(range(n_members))
    else:
        if not 0 <= member < n_members:
            raise ExportError(f"--member {member}: the run has {n_members} member(s)")
        chosen = [member]
    meta = run.store_meta()
    _check_widths(cfg.model, meta, run_dir)
    if out.exists() and any(out.iterdir()):
        ours = {*EXPORT_FILES, *(name + ".tmp" for name in EXPORT_FILES)}
        others = sorted(p.name for p in out.iterdir() if p.name not in ours)
        if others:
            raise ExportError(
                f"{out} holds other files than an export ({', '.join(others[:5])}); "
                "choose an empty or new directory"
            )
        if not force:
            raise ExportError(f"{out} holds an export; pass --force to overwrite it")
    params = load_best_params(run_dir, cfg, n_members)
    tensors: dict[str, np.ndarray] = {}
    for j, m in enumerate(chosen):
        one = _member(params, m)
        state = flax_to_torch(one, cfg.model)
        prefix = f"members.{j}." if ensemble else ""
        tensors |= {prefix + k: v for k, v in state.items()}
    n_keys = len(key_map(cfg.model)) * len(chosen)
    if len(tensors) != n_keys:
        raise ExportError(f"{len(tensors)} tensors for {len(chosen)} member(s), expected {n_keys}")
    views = meta["views"]
    cameras = list(dict.fromkeys(v["camera"] for v in views))
    hub_datasets = _hub_datasets(meta, datasets)
    config = {
        "type": TYPE,
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": dict(vars(cfg.model)),
        "time_features": cfg.model.time_features,
        "nominal_horizon_s": cfg.model.nominal_horizon_s,
        "stride_s": float(meta["stride_s"]),
        "state_dim": int(meta["state_dim"]),
        "state_key": meta.get("state_key", "observation.state"),
        "views": views,
        "cameras": cameras,
        "view_dim": int(meta["view_dim"]),
        # Training saw the features as stored: the server rounds its CLS features the same way.
        "features_dtype": str(meta.get("features_dtype", "float32")),
        # Only what serving needs, and nothing of this machine: the encoder weights are named
        # by file name and checked by their sha256, the run by its directory's name.
        "encoder": _portable_encoder(meta["encoder"]),
        "encoder_provenance": encoder_provenance(_portable_encoder(meta["encoder"])),
        "alert": _alert(run_dir),
        "ensemble": bool(ensemble),
        "members": chosen,
        "member_hparams": [hparams[m] for m in chosen],
        "n_tensors": len(tensors),
        "run": {
            "name": run_dir.name,
            "config_name": cfg.name,
            "task": assets.get("task"),
            # False for a run that did not learn V_mc (train.mc_weight=0, the binary-only
            # ablation): its V_mc output is an untrained head's
            "v_mc_learnt": cfg.train.mc_weight > 0.0,
        },
    }
    card = model_card(
        config,
        eval_figures(run_dir, chosen, n_members, run.store_url),
        hub_datasets,
        meta.get("sources", []),
    )
    # Every file is written in a directory beside `out`, config.json (which readers require:
    # `load_export_config`) last, and the directory renamed into place once whole; an old export
    # is moved aside first and deleted after. A kill leaves the old export or the new one, never
    # a part or a mix (or, in the instant between the two renames, none: the next run writes
    # it); what it leaves beside `out` the next run removes.
    out = out.absolute()  # `.` has no name to put beside it
    new, aside = out.with_name(out.name + WRITING), out.with_name(out.name + REPLACED)
    for leftover in (new, aside):
        shutil.rmtree(leftover, ignore_errors=True)
    new.mkdir(parents=True)
    write_safetensors(
        new / WEIGHTS_FILE, tensors, {"format": FORMAT, "members": json.dumps(chosen)}
    )
    atomic.write_text(new / TRAINING_CONFIG_FILE, (run_dir / RUN_CONFIG_FILE).read_text())
    atomic.write_text(new / CARD_FILE, card)
    atomic.write_json(new / CONFIG_FILE, config)
    if out.exists():
        os.rename(out, aside)
    os.rename(new, out)
    atomic.fsync_dir(out.parent)
    shutil.rmtree(aside, ignore_errors=True)
    return config


# ------------------------------------------------------------------------------ the model card

# A Hub repo id: ORG/NAME of letters, digits, `-`, `_` and `.` (huggingface_hub's rule, which
# the card's `datasets` must follow for the Hub to link them).
REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]*[A-Za-z0-9]$")
# Meta's DINOv3 backbones as named on the Hub (facebook/dinov3-vitl16-pretrain-lvd1689m) and in
# its torch.hub files (dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth).
_DINOV3_NAME = re.compile(r"dinov3[-_](vit[a-z0-9+]+)[-_]pretrain[-_](lvd1689m|sat493m)", re.I)


def encoder_hub_id(encoder: Mapping[str, Any]) -> str | None:
    """The Hub id of the encoder's weights when their file or folder name is one of Meta's
    DINOv3 backbones (the card's `base_model`), else None (random-initialised, or renamed)."""
    if encoder.get("random_init") or not encoder.get("weights"):
        return None
    m = _DINOV3_NAME.search(str(encoder["weights"]))
    return f"facebook/dinov3-{m[1].lower()}-pretrain-{m[2].lower()}" if m else None


def _hub_datasets(meta: Mapping[str, Any], given: Sequence[str] | None) -> list[str]:
    if given:
        bad = [d for d in given if not REPO_ID.match(d)]
        if bad:
            raise ExportError(f"--dataset {bad[0]!r}: not a Hub dataset id (ORG/NAME)")
        return list(dict.fromkeys(given))
    # lerobot keeps a Hub dataset ORG/NAME under $HF_LEROBOT_HOME/ORG/NAME (its default root).
    from vfjax.formats.lerobot import lerobot_home

    home = lerobot_home().absolute()
    found = []
    for source in meta.get("sources", []):
        root = Path(str(source.get("root", ""))).absolute()
        if root.is_relative_to(home) and REPO_ID.match(rel := root.relative_to(home).as_posix()):
            found.append(rel)
    return list(dict.fromkeys(found))


CARD_TAGS = ("vfjax", "valueformer", "value-function", "failure-detection", "robotics",
             "lerobot", "safetensors")  # fmt: skip
# The store's encoder record as the card's `encoder` metadata (no path: the weights' file name).
CARD_ENCODER_KEYS = ("name", "family", "size", "weights", "weights_sha256", "random_init", "seed",
                     "resolution", "compute_dtype", "pretraining")  # fmt: skip
# metrics.json figure -> (model-index metric type, the card's name for it); detection figures
# are of p_fail per frame, on the split `vf eval` names.
_VALUE_FIGURES = {
    "mse": ("mse", "V_mc MSE"),
    "mae": ("mae", "V_mc MAE"),
    "delta_v": ("delta_v", "delta V (mean V_mc of successes - of failures)"),
}
_DETECTION_FIGURES = {
    "auroc": ("roc_auc", "p_fail AUROC (per frame)"),
    "average_precision": ("average_precision", "p_fail average precision (per frame)"),
    "tpr_at_threshold": ("tpr_at_fpr", "true-positive rate at the alert threshold"),
}


def eval_figures(
    run_dir: Path, chosen: list[int], n_members: int, store_url: str | None = None
) -> dict[str, Any] | None:
    """What `vf eval` measured of the exported member(s), or None when it never ran.

    An ensemble, or the one member of a one-member run: the run's figures
    (`RUN/eval/metrics.json`). One member of several: its own report (`eval/member-M/`, where
    members differ in more than their seed) or its row of the run's `members`.
    """
    from vfjax.eval_run import same_store

    path = run_dir / "eval" / "metrics.json"
    if not path.is_file():
        return None
    m = chosen[0]
    own = run_dir / "eval" / f"member-{m}" / "metrics.json"
    if len(chosen) == 1 and n_members > 1 and own.is_file():
        path = own
    try:
        metrics = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ExportError(f"{path}: not JSON ({e})") from None
    sections = {"value": metrics.get("value") or {}, "detection": metrics.get("detection") or {}}
    if len(chosen) == 1 and n_members > 1 and path != own:
        row = next((r for r in metrics.get("members", []) if r.get("member") == m), {})
        sections = {"value": row, "detection": row}
    figures = [
        (kind, name, float(sections[section][key]))
        for section, table in (("value", _VALUE_FIGURES), ("detection", _DETECTION_FIGURES))
        for key, (kind, name) in table.items()
        if isinstance(sections[section].get(key), int | float)
    ]
    return {
        "file": path.relative_to(run_dir).as_posix(),
        "figures": figures,
        "split": metrics.get("split_source") or metrics.get("split"),
        "episodes": (metrics.get("episodes") or {}).get("evaluated"),
        "fpr_target": (metrics.get("detection") or {}).get("fpr_target"),
        # Measured on the store the run was trained on (its validation episodes), or another.
        "own_store": "store" not in metrics or same_store(metrics["store"], store_url),
    }


def model_card(
    config: Mapping[str, Any],
    evaluation: Mapping[str, Any] | None,
    datasets: Sequence[str],
    sources: Sequence[Mapping[str, Any]] = (),
) -> str:
    """The export's README.md: Hub metadata (YAML front matter) and a page for people."""
    from huggingface_hub import EvalResult, ModelCardData

    run, encoder, model = config["run"], config["encoder"], config["model"]
    name = f"vfjax-{run['name']}"
    base = encoder_hub_id(encoder)
    results = []
    if evaluation and evaluation["figures"]:
        # The dataset the figures were measured on: the training data's own validation
        # episodes (the first dataset's id stands for the store), or a store of its own.
        on = datasets[0] if datasets and evaluation["own_store"] else "local"
        for kind, label, value in evaluation["figures"]:
            results.append(EvalResult(
                task_type="robotics", task_name="value estimation and failure detection",
                dataset_type=on, dataset_name=str(evaluation["split"] or "evaluation episodes"),
                dataset_split="validation", metric_type=kind, metric_name=label,
                metric_value=round(value, 6),
            ))  # fmt: skip
    data = ModelCardData(
        library_name="vfjax",
        pipeline_tag="robotics",
        tags=[*CARD_TAGS, encoder.get("family") or "dinov3"],
        base_model=base,
        datasets=list(datasets) or None,
        model_name=name if results else None,
        eval_results=results or None,
        # What serving needs of the frozen encoder, which is never part of the export.
        encoder={k: encoder.get(k) for k in CARD_ENCODER_KEYS},
    )
    cameras = ", ".join(f"`{c}`" for c in config["cameras"])
    views = ", ".join(v["name"] for v in config["views"])
    if datasets:
        trained_on = ", ".join(f"[{d}](https://huggingface.co/datasets/{d})" for d in datasets)
    elif sources:
        trained_on = "local LeRobot datasets: " + "; ".join(
            f"`{Path(str(s.get('root', '?'))).name}` ({s.get('codebase_version')}, "
            f"{s.get('source')}, {s.get('n_episodes')} episodes)"
            for s in sources
        )
    else:
        trained_on = "a feature store that names no dataset"
    alert = config["alert"]
    family = encoder.get("family") or "dinov3"
    installed = family != "dinov3" and not encoder.get("random_init")
    feature = "CLS" if (encoder.get("token") or "cls") == "cls" else "pooled"
    lines = [
        f"# {name}",
        "",
        f"A ValueFormer critic trained with vfjax: a causal transformer over a frozen {family} "
        f"encoder's {feature} features of the robot's camera views and its state, giving per "
        "tick the smooth value `V_mc` and the failure probability `p_fail = 1 - V_bin`.",
        "",
        "## What it needs",
        "",
        f"- **Encoder (not included):** {config['encoder_provenance']}. "
        + (
            "`vf serve` rebuilds it from its seed (a test or demo critic)."
            if encoder.get("random_init")
            else "Its weights install with vfjax (the torch extra); `vf serve` checks their sha256."
            if installed
            else "Its weights are named here by file name and sha256 only"
            + (f" (`base_model`: {base})" if base else "")
            + "; `vf serve --encoder-weights` checks the weights it is given against the sha256."
        ),
        f"- **Inputs:** cameras {cameras} (views {views}); state `{config['state_key']}` of "
        f"{config['state_dim']} values; one tick every {config['stride_s']:g} s, a window of "
        f"{model['seq_len']} ticks; time features `{config['time_features']}`.",
        f"- **Alert:** p_fail >= {alert['threshold']:g} ({alert['threshold_source']}), "
        f"{alert['sustain_samples']} tick(s) in a row.",
        "",
        "## Training",
        "",
        f"- Data: {trained_on}.",
        f"- Configuration `{run['config_name']}`, task `{run['task']}`; member(s) "
        f"{config['members']}{' (an ensemble)' if config['ensemble'] else ''}. The whole "
        f"configuration is `{TRAINING_CONFIG_FILE}`.",
        *(
            []
            if run.get("v_mc_learnt", True)
            else [
                "- **This critic did not learn `V_mc`** (`train.mc_weight=0`, the binary-only "
                "ablation): its `V_mc` output is an untrained head's. Use `p_fail` only."
            ]
        ),
        "",
        "## Evaluation",
        "",
    ]
    if results:
        lines += [
            f"From `vf eval` ({evaluation['file']}): {evaluation['split']}"
            + (f", {evaluation['episodes']} episodes" if evaluation["episodes"] else "")
            + ".",
            "",
            "| metric | value |",
            "| --- | --- |",
            *(f"| {r.metric_name} | {r.metric_value:.4g} |" for r in results),
        ]
    elif evaluation:
        lines.append(f"`{evaluation['file']}` holds no metrics to report.")
    else:
        lines.append(
            "No evaluation was run for this export: `vf eval RUN`, then `vf export` again, "
            "records its metrics here."
        )
    lines += [
        "",
        "## Use",
        "",
        "```",
        "hf download REPO_ID                  # into the Hugging Face cache, where the Hub is reachable",
        "vf serve REPO_ID"
        + ("" if installed or encoder.get("random_init") else " --encoder-weights DINOV3_WEIGHTS")
        + "   # from the cache, offline",
        "```",
        "",
    ]
    return f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines)


def _portable_encoder(encoder: dict[str, Any]) -> dict[str, Any]:
    """The store's encoder record with its weights' path cut to the file or folder name."""
    out = dict(encoder)
    if out.get("weights"):
        out["weights"] = Path(str(out["weights"])).name
    return out


def _member(params, m: int) -> dict:
    return {
        k: (_member(v, m) if isinstance(v, Mapping) else np.asarray(v)[m])
        for k, v in params.items()
    }


def _check_widths(model: ModelConfig, meta: dict[str, Any], run_dir: Path) -> None:
    got = (len(meta["views"]), int(meta["view_dim"]), int(meta["state_dim"]))
    want = (model.n_views, model.view_dim, model.state_dim)
    if got != want:
        raise ExportError(
            f"{run_dir}: the store has {got[0]} views x {got[1]} dims and state {got[2]}, the "
            f"model {want[0]} x {want[1]} and state {want[2]}"
        )
