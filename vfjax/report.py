"""The evaluation report: `RUN/eval/report.md` and its figures (matplotlib, Agg).

Written for a person deciding whether to trust the critic, who has not read the code: every
figure has a sentence saying what to look for, every number its definition and its confidence
interval, and the first lines name the encoder (loudly when it was random-initialised).

Reads predictions (`vfjax.predict`) and typed metrics (`vfjax.evaluate`); `vfjax.eval_run`
decides which reports a run gets and writes them.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from vfjax import metrics as M
from vfjax.evaluate import Interval, Metrics, SweepRow, detection_frames
from vfjax.formats import atomic
from vfjax.predict import SIGNATURE_RULES, SIGNATURES, EpisodeInfo, Predictions

GREEN, ORANGE = "#2ca02c", "#ff7f0e"


def fmt(x: Any, digits: int = 3) -> str:
    """A figure as the reports print it: "n/a" when undefined, small values in `g` form."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e-2 and x != 0 else f"{x:.{digits}f}"
    return str(x)


_fmt = fmt  # the name vfjax/cli/demo.py imports


def _ci(value: Any, interval: Interval | None) -> str:
    """A figure with its bootstrap interval when it has one."""
    if interval is None or interval.low is None:
        return fmt(value)
    return f"{fmt(value)} [{fmt(interval.low)}, {fmt(interval.high)}]"


def hparam_text(name: str, value) -> str:
    """A member's hyperparameter as a reader wants it (label shapes by name)."""
    if name == "label_shape":
        from vfjax.config import SHAPE_NAMES

        return SHAPE_NAMES[int(value)]
    return str(value)


def member_title(member: int, hparams: dict[str, Any], varied: list[str]) -> str:
    """The title of one member's report: the hyperparameters that set it apart."""
    return f"ValueFormer evaluation: member {member} (" + ", ".join(
        f"{k} {hparam_text(k, hparams[k])}" for k in varied) + ")"  # fmt: skip


@dataclass(frozen=True)
class Extras:
    """What a report can draw beyond the run's predictions (the paper's per-episode figure):
    `gamma`, the clean-success reference curve gamma^(N-1-k) for each episode's length; `at_init`
    and `at_init_metrics`, the same members at initialisation (epoch 0, `vf eval --at-init`);
    `mc_learnt` False for a run that did not learn V_mc (train.mc_weight=0)."""

    gamma: float | None = None
    mc_learnt: bool = True
    at_init: Predictions | None = None
    at_init_metrics: Metrics | None = None


def _episode_panel(
    ax, pred: Predictions, ep: EpisodeInfo, threshold: float | None, title=None, extras=None
):
    cols = pred.columns
    sl = ep.rows
    t = cols["timestamp"][sl]
    extras = extras or Extras()
    if extras.gamma is not None:  # what V_mc's label would be had the episode succeeded cleanly
        n = len(t)
        ref = extras.gamma ** (n - 1 - np.arange(n, dtype=float))
        ax.plot(t, ref, color="0.6", ls=":", lw=1, label="clean success (same length)")
    if extras.at_init is not None:
        ax.plot(t, extras.at_init.columns["v_mc"][sl], color="0.45", lw=0.9,
                label="V_mc at initialisation")  # fmt: skip
    for s, e in ep.segments:
        ax.axvspan(s, e, color="red", alpha=0.12, lw=0)
    flag = cols["takeover"][sl]
    if flag.any():
        ax.fill_between(t, 0, 1, where=flag, color="tab:blue", alpha=0.12, step="post", lw=0)
    if np.isfinite(cols["label_mc"][sl]).any():
        ax.plot(t, cols["label_mc"][sl], "k--", lw=1, label="V_mc label")
    ax.plot(t, cols["v_mc"][sl], color=GREEN, lw=1.6, label="V_mc")
    ax.plot(t, cols["p_fail"][sl], color=ORANGE, lw=1.2, label="p_fail")
    if threshold is not None and math.isfinite(threshold):
        ax.axhline(threshold, color=ORANGE, ls=":", lw=1)
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(
        title or f"episode {ep.episode} ({ep.source}, {ep.outcome or 'unknown'})", fontsize=9
    )
    ax.tick_params(labelsize=7)


def plot_overlays(
    pred: Predictions, episodes: list[EpisodeInfo], threshold, out: Path, max_n=12, extras=None
):
    eps = episodes[:max_n]
    n_cols = min(4, max(1, len(eps)))
    n_rows = -(-len(eps) // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4 * n_cols, 2.6 * n_rows), squeeze=False)
    for ax in axes.flat[len(eps) :]:
        ax.axis("off")
    for ax, ep in zip(axes.flat, eps, strict=False):
        _episode_panel(ax, pred, ep, threshold, extras=extras)
    axes.flat[0].legend(fontsize=7, loc="upper left")
    fig.supxlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def plot_signatures(pred: Predictions, metrics: Metrics, threshold, out: Path, extras=None):
    by_id = {e.episode: e for e in pred.episodes}
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.2))
    for ax, name in zip(axes, SIGNATURES, strict=True):
        sig = metrics.signatures.get(name)
        if sig is None:
            ax.text(0.5, 0.5, f"{name}:\nnone in this split", ha="center", va="center")
            ax.axis("off")
            continue
        ep = by_id[sig.episode]
        _episode_panel(
            ax, pred, ep, threshold, title=f"{name} (episode {ep.episode})", extras=extras
        )
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def pr_curve(score, positive):
    """(recall, precision), from the highest score down."""
    order = np.argsort(-score, kind="mergesort")
    y = positive[order]
    tp = np.cumsum(y)
    precision = tp / np.arange(1, len(y) + 1)
    recall = tp / max(1, y.sum())
    return np.r_[0.0, recall], np.r_[1.0, precision]


def plot_pr_roc(pred: Predictions, metrics: Metrics, out: Path) -> None:
    s, y = detection_frames(pred, metrics.split)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.8))
    det = metrics.detection
    if y.any() and (~y).any():
        r, p = pr_curve(s, y)
        a.plot(r, p, color=ORANGE)
        fpr, tpr, _ = M.roc_curve(s, y)
        b.plot(fpr, tpr, color=ORANGE)
        if det.threshold is not None:
            b.plot([det.fpr_at_threshold], [det.tpr_at_threshold], "ko")
            b.annotate(
                f"  alert threshold {det.threshold:.3f}",
                (det.fpr_at_threshold, det.tpr_at_threshold),
                fontsize=8,
            )
        a.axhline(y.mean(), color="grey", ls=":", lw=1)
    b.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
    a.set(xlabel="recall", ylabel="precision", title=f"PR (AP {fmt(det.average_precision)})")
    b.set(xlabel="false-positive rate", ylabel="true-positive rate",
          title=f"ROC (AUROC {fmt(det.auroc)})")  # fmt: skip
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def read_history(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def plot_training(history: list[dict[str, float]], out: Path, mc_learnt: bool = True) -> None:
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    shown = "val_mse" if mc_learnt else "val_loss_bin"  # what a run without V_mc selects on
    for m in sorted({int(h["member"]) for h in history}):
        hs = [h for h in history if int(h["member"]) == m]
        ep = [h["epoch"] for h in hs]
        a.plot(ep, [h["loss"] for h in hs], lw=1, label=f"member {m}")
        b.plot(ep, [h[shown] for h in hs], lw=1)
    loss = "V_mc BCE + beta V_bin" if mc_learnt else "beta V_bin: no V_mc"
    a.set(xlabel="epoch", ylabel="training loss", title=f"training loss ({loss})")
    if mc_learnt:
        b.set(xlabel="epoch", ylabel="validation MSE", title="validation MSE of V_mc", yscale="log")
    else:
        b.set(xlabel="epoch", ylabel="validation loss", title="validation loss of V_bin")
    if len(a.lines) <= 10:
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def write_report(
    out_dir: Path,
    pred: Predictions,
    metrics: Metrics,
    *,
    run_dir: Path,
    title: str = "ValueFormer evaluation",
    extras: Extras | None = None,
) -> Path:
    """`out_dir/report.md` with its PNGs; returns the report's path."""
    extras = extras or Extras()
    out_dir.mkdir(parents=True, exist_ok=True)
    thr = metrics.alert.threshold
    split_eps = [e for e in pred.episodes if e.split == metrics.split and e.outcome is not None]
    # Overlays: failures and mistakes first, they are what a reader checks.
    ordered = sorted(
        split_eps, key=lambda e: (e.outcome == "success" and not e.has_mistakes, e.episode)
    )
    plot_overlays(pred, ordered, thr, out_dir / "overlays.png", extras=extras)
    plot_signatures(pred, metrics, thr, out_dir / "signatures.png", extras=extras)
    plot_pr_roc(pred, metrics, out_dir / "pr_roc.png")
    history = read_history(run_dir / "history.csv")
    if history:
        plot_training(history, out_dir / "training.png", extras.mc_learnt)

    v, d, el, cf, ci = (
        metrics.value, metrics.detection, metrics.episode_level, metrics.conformal, metrics.ci
    )  # fmt: skip
    n = metrics.episodes
    split_source = (
        metrics.source.split_source if metrics.source is not None
        else "the run's validation episodes, never trained on"
    )  # fmt: skip
    lines = [f"# {title}", "", f"Run: `{run_dir}`", ""]
    if metrics.random_init_encoder:
        lines += [
            "> **The encoder was random-initialised.** Its features carry no visual meaning, so "
            "these numbers say that the pipeline works end to end, not how well ValueFormer "
            "judges real camera images. Extract with real DINOv3 weights for meaningful figures.",
            "",
        ]
    if not extras.mc_learnt:
        lines += [
            "> **This run did not learn V_mc** (train.mc_weight=0, the binary-only ablation): "
            "the V_mc figures below are those of an untrained head. Read p_fail only.",
            "",
        ]
    lines += [
        f"Encoder: {metrics.encoder}", "",
        f"Evaluated on the **{metrics.split}** split: {n.evaluated} episodes "
        f"({n.success} successes, {n.failure} failures, {n.rollout} policy rollouts, "
        f"{n.with_mistakes} with a mistake segment): "
        + split_source
        + f". Members: "
        f"{metrics.n_members}" + (" (the ensemble averages their probabilities)."
                                  if metrics.n_members > 1 else "."),
        "", "Brackets are 95 % bootstrap intervals over episodes "
        f"({metrics.n_boot} resamples): with few episodes they are wide, and they say so.", "",
        "## Progress: the smooth head V_mc", "",
        "| figure | value | what it means |", "|---|---|---|",
        f"| validation MSE | {_ci(v.mse, ci.mse)} | mean squared error of V_mc against "
        "the stage-aware label, per frame |",
        f"| validation MAE | {_ci(v.mae, ci.mae)} | mean absolute error, per frame |",
        f"| rollout MAE | {fmt(v.rollout_mae)} | the same on the {v.rollout_episodes} "
        "policy-rollout episodes only |",
        f"| mean V on success | {fmt(v.mean_v_success)} | average V_mc over frames of "
        "successful episodes |",
        f"| mean V on failure | {fmt(v.mean_v_fail)} | the same on failed episodes |",
        f"| separation Delta V | {_ci(v.delta_v, ci.delta_v)} | success minus "
        "failure; MC-smooth keeps partial credit, so it is not the larger the better |",
        f"| value-order correlation | {fmt(v.voc_median)} | median Spearman correlation of "
        "V_mc with time on successes (1: it only rises) |",
        "", "## Mistakes: the sharp head p_fail = 1 - V_bin", "",
        "| figure | value | what it means |", "|---|---|---|",
        f"| AUROC | {_ci(d.auroc, ci.auroc)} | per frame, mistake frames positive "
        f"({d.positive_frames} of {d.frames} scored frames; ignore-masked frames left out) |",
        f"| average precision | {_ci(d.average_precision, ci.average_precision)} | "
        "area under the PR curve; chance is the positive share |",
        f"| alert threshold | {fmt(d.threshold)} | p_fail at which {d.fpr_target:.0%} of "
        f"good frames alert (measured: {fmt(d.fpr_at_threshold)}); the server's default |",
        f"| recall at the threshold | {fmt(d.tpr_at_threshold)} | share of mistake frames "
        "above it |",
        f"| flagged before onset | {_ci(d.detected_before_share, ci.detected_before)} "
        f"| share of the {d.onsets} mistake onsets (an interval's start, a takeover's start) "
        f"with a sustained alert ({d.sustain_samples} samples in a row) before them, within "
        f"{d.window_s:.0f} s |",
        f"| flagged at all | {fmt(d.detected_share)} | the same, within {d.window_s:.0f} s "
        "either side |",
        f"| median lead | {fmt(d.median_lead_s)} s | onset time minus the first sustained "
        "alert that began within the window (positive: the alert came first) |",
        f"| onset episodes flagged before onset | {fmt(d.onset_episodes_detected_before_share)} "
        f"| counted per episode (the paper's \"one of twenty onset episodes\"): share of the "
        f"{d.onset_episodes} episodes with a mistake whose first onset had a sustained alert "
        "before it, within the window; the rows above count every onset or takeover |",
        f"| flagged before takeover | {fmt(d.detected_before_takeover_share)} | Table IV's "
        f"question, counted as above: share of the {d.takeovers} operator takeovers whose "
        f"first sustained alert beginning within {d.window_s:.0f} s either side came before "
        f"them; median lead {fmt(d.median_takeover_lead_s)} s over every takeover flagged in "
        "the window, late alerts negative |",
        f"| flagged before takeover, the paper's way | "
        f"{fmt(d.paper_detected_before_takeover_share)} | Table IV as the paper counts it: "
        f"share of the {d.takeovers} takeovers with a sustained alert on at any point in the "
        f"{d.window_s:.0f} s before them (one raised earlier and still on counts) |",
        f"| median lead before takeover, the paper's way | "
        f"{fmt(d.paper_median_takeover_lead_s)} s | takeover time minus the first moment in "
        f"those {d.window_s:.0f} s with the alert on, over the detected takeovers only: "
        "positive by construction |",
        f"| false alarms per minute | {fmt(d.false_alarms_per_minute)} | sustained alerts "
        f"starting on good frames ({d.false_alarms} in {fmt(d.negative_minutes)} min); "
        "an alert matched to an onset or takeover is its early warning, not a false alarm |",
        f"| failed episodes flagged | {fmt(el.failed_flagged_share)} | episode level (as "
        f"SAFE reports it), of {el.failed_episodes}; first alert at "
        f"{fmt(el.mean_detection_time_frac)} of the episode on average |",
        f"| clean successes flagged | {fmt(el.clean_success_flagged_share)} | of "
        f"{el.clean_successes}: episode-level false alarms |",
        f"| conformal threshold | {fmt(cf.threshold)} | split-conformal at alpha "
        f"{cf.alpha}: calibrated on half the episodes it gave a false-positive rate of "
        f"{fmt(cf.holdout_fpr)} on the other half |",
        "", "## The four rollout signatures", "",
        "The paper's four canonical curves, one median episode of each kind from this split "
        "(chosen by its annotations, not by how well it was predicted). Green: V_mc; dashed: "
        "its label; orange: p_fail and the alert threshold; red bands: mistake segments; blue: "
        "operator takeovers.", "", "![signatures](signatures.png)", "",
        "| signature | rule | episodes | shown |", "|---|---|---|---|",
    ]  # fmt: skip
    for name in SIGNATURES:
        sig = metrics.signatures.get(name)
        lines.append(
            f"| {name} | {SIGNATURE_RULES[name]} | {sig.count if sig else 0} | "
            f"{sig.episode if sig else 'none'} |"
        )
    lines += [
        "", "## Every evaluated episode", "",
        "Failures and episodes with mistakes first (at most 12)"
        + ("; dotted gray: the clean-success curve for the same length (where V_mc's label "
           "would be had the episode succeeded cleanly)" if extras.gamma is not None else "")
        + ("; solid gray: V_mc of the same members at initialisation"
           if extras.at_init is not None else "") + ".",
        "", "![overlays](overlays.png)",
        "", "## Detection curves", "", "![pr and roc](pr_roc.png)", "",
    ]  # fmt: skip
    if extras.at_init_metrics is not None:
        av, ad = extras.at_init_metrics.value, extras.at_init_metrics.detection
        lines += [
            "## At initialisation and trained", "",
            "The same members with their initial parameters (epoch 0: what training started "
            "from, drawn from each member's seed), on the same episodes: what training added.",
            "", "| figure | at initialisation | trained |", "|---|---|---|",
            f"| MSE of V_mc | {fmt(av.mse)} | {fmt(v.mse)} |",
            f"| MAE of V_mc | {fmt(av.mae)} | {fmt(v.mae)} |",
            f"| Delta V | {fmt(av.delta_v)} | {fmt(v.delta_v)} |",
            f"| AUROC of p_fail | {fmt(ad.auroc)} | {fmt(d.auroc)} |",
            f"| average precision of p_fail | {fmt(ad.average_precision)} | "
            f"{fmt(d.average_precision)} |", "",
        ]  # fmt: skip
    if history:
        lines += ["## Training", "", "![training](training.png)", ""]
    if metrics.n_members > 1:
        lines += [
            "## Members",
            "",
            "| member | MSE | MAE | Delta V | AUROC | AP |",
            "|---|---|---|---|---|---|",
        ]
        for m in metrics.members:
            lines.append(
                f"| {m.member} | {fmt(m.mse)} | {fmt(m.mae)} | {fmt(m.delta_v)} | "
                f"{fmt(m.auroc)} | {fmt(m.average_precision)} |"
            )
        lines.append("")
    lines += [
        "Files: `metrics.json` (every figure above), `predictions.parquet` (per sample: episode, "
        "frame, time, v_mc, p_fail, labels, mask).",
    ]
    return atomic.write_text(out_dir / "report.md", "\n".join(lines) + "\n")


# The sweep table's columns in report.md (results.csv has every SweepRow field).
SWEEP_SHOWN = ("group", "member", "shape", "seed", "best_epoch", "val_mse_own_target", "mse",
               "mae", "delta_v", "auroc", "average_precision")  # fmt: skip


def write_sweep_report(out_dir: Path, sweep_dir: Path, rows: list[SweepRow]) -> Path:
    """SWEEP/eval/: results.csv and report.md with the per-member table and the sweep scatter
    (validation MSE of V_mc against average precision of p_fail, one colour per group)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    records = [r.to_dict() for r in rows]
    buf = io.StringIO()
    writer = csv.DictWriter(
        buf, fieldnames=list(dict.fromkeys(k for r in records for k in r)), lineterminator="\n"
    )
    writer.writeheader()
    writer.writerows(records)
    atomic.write_text(out_dir / "results.csv", buf.getvalue())
    fig, ax = plt.subplots(figsize=(6, 4.2))
    groups = list(dict.fromkeys(r.group for r in rows))
    for g in groups:
        rs = [r for r in rows if r.group == g and not r.ensemble_of_run]
        ax.scatter([r.mse for r in rs], [r.average_precision or np.nan for r in rs],
                   label=g, s=28)  # fmt: skip
        es = [r for r in rows if r.group == g and r.ensemble_of_run]
        if es:
            ax.scatter([r.mse for r in es], [r.average_precision or np.nan for r in es],
                       marker="*", s=120, edgecolor="k", label=f"{g} (ensemble)")  # fmt: skip
    ax.set(xlabel="validation MSE of V_mc (lower is better)",
           ylabel="average precision of p_fail (higher is better)", title="sweep members")  # fmt: skip
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "sweep.png", dpi=90)
    plt.close(fig)
    spec = json.loads((sweep_dir / "sweep.json").read_text())
    lines = [
        f"# Sweep `{spec['name']}`: evaluation", "",
        "Every member evaluated on its run's validation episodes against the configuration's "
        "own labels (for a label-shape ablation: the MC-smooth target, as the paper's Table III "
        "does); `val_mse_own_target` is the validation MSE on the member's own target at its "
        "kept checkpoint, the checkpoint criterion (for a member kept by another figure, "
        "results.csv's `selected_on`, that figure chose the epoch). Each run's full report is "
        "in `RUN/eval/report.md`.", "",
        "![sweep](sweep.png)", "",
        "| " + " | ".join(SWEEP_SHOWN) + " |", "|" + "---|" * len(SWEEP_SHOWN),
    ]  # fmt: skip
    for r in records:
        lines.append("| " + " | ".join(fmt(r[c]) if r[c] not in ("", None) else ""
                                        for c in SWEEP_SHOWN) + " |")  # fmt: skip
    lines += ["", "Per-run reports:", ""]
    for run in dict.fromkeys(r.run for r in rows):
        rel = Path(run).relative_to(sweep_dir)
        lines.append(f"- [{rel}](../{rel}/eval/report.md)")
    return atomic.write_text(out_dir / "report.md", "\n".join(lines) + "\n")


def write_members_index(out_dir: Path, metrics: Metrics, varied: list[str], reports: list[Path]):
    """RUN/eval/report.md for a run whose members differ in more than their seed: the members'
    table and a link to each member's own report."""
    lines = [
        "# ValueFormer evaluation: a run of several different members", "",
        f"Encoder: {metrics.encoder}", "",
        f"The members differ in {', '.join(varied)}, so their mean is not an ensemble to deploy: "
        "each member has its own report. Figures on the validation split "
        f"({metrics.episodes.evaluated} episodes).", "",
        "| member | " + " | ".join(varied) + " | MSE | MAE | Delta V | AUROC | AP | report |",
        "|---|" + "---|" * (len(varied) + 6),
    ]  # fmt: skip
    hparams = metrics.members_hparams or []
    for m, rep in zip(metrics.members, reports, strict=True):
        hp = hparams[m.member]
        lines.append(
            f"| {m.member} | " + " | ".join(hparam_text(k, hp.get(k)) for k in varied) + " | "
            f"{fmt(m.mse)} | {fmt(m.mae)} | {fmt(m.delta_v)} | {fmt(m.auroc)} | "
            f"{fmt(m.average_precision)} | [report]({rep.relative_to(out_dir)}) |"
        )
    return atomic.write_text(out_dir / "report.md", "\n".join(lines) + "\n")
