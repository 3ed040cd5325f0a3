"""`vf filter`: a new LeRobot dataset without the rollouts the critic scores badly, to prune a
dataset before training (docs/weights.md, the paper's future work).

The critic's answers are `vf eval`'s predictions held onto the dataset's frames by the join
`vf weights` uses (`vfjax.cli.weights._join`, `vfjax.sidecar.join`); each episode is scored on
its own samples, the critic's answers every `stride_s`, with the alert rule `vf eval` counts and
the server raises (`vfjax.metrics.sustained_alerts`), and lerobot's own dataset tools write the
kept episodes (`features.filter`). Only typer and the standard library at the top.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from vfjax.cli.errors import check, fail
from vfjax.cli.weights import DatasetIndex, RunArg, _join

DROP_RULES = ("alerted", "low-progress")
PROGRESS_THRESHOLD = 0.5  # low-progress: the default final V_mc below which an episode goes
REPORT_FILE = "meta/valueformer_filter.json"  # inside the new dataset
REPORT_FORMAT, REPORT_VERSION = "vfjax-filter", 1
METRICS_FILE = "metrics.json"  # beside the predictions: vf eval's, with the alert rule


@dataclass(frozen=True)
class Rule:
    """When an episode is dropped (the report records it)."""

    drop: str  # alerted: a sustained alert; low-progress: the last V_mc below threshold
    threshold: float  # on p_fail (alerted) or on V_mc (low-progress)
    threshold_source: str  # the metrics.json it came from, or --threshold, or the default
    sustain_samples: int | None  # alerted: samples in a row at or above the threshold
    drop_takeovers: bool  # also drop episodes with takeover frames (kept by default)
    keep_unscored: bool  # keep episodes without predictions instead of failing


def _number(x) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def score_episodes(joined, rule: Rule) -> list[dict[str, Any]]:
    """One record per episode of the dataset, in episode order: its scores on the critic's
    samples, `flagged` (the rule's verdict), `decision` (keep or drop: a flagged episode with
    takeover frames is kept unless the rule drops those too), `reason`, and `new_episode_index` (its index in the
    filtered dataset, as lerobot's delete_episodes renumbers the kept ones; None if dropped)."""
    import numpy as np

    from vfjax.metrics import sustained_alerts

    f = joined.frames
    pos, _, sample_ep = joined.samples  # the answers' frame rows, sorted, and their episodes
    episodes, start, length = np.unique(f["episode_index"], return_index=True, return_counts=True)
    lo = np.searchsorted(sample_ep, episodes, side="left")
    hi = np.searchsorted(sample_ep, episodes, side="right")
    records, kept = [], 0
    for e, s, n, a, b in zip(episodes, start, length, lo, hi, strict=True):
        rows = pos[a:b]
        rec: dict[str, Any] = {
            "episode_index": int(e),
            "new_episode_index": None,
            "frames": int(n),
            "samples": len(rows),
            "takeover": bool(f["takeover"][s : s + n].any()),
            "final_v_mc": None,
            "min_v_mc": None,
            "max_p_fail": None,
            "first_alert_s": None,
            "alert_samples": None,
        }
        if not len(rows):
            bad, why = False, "no predictions; kept (--keep-unscored)"
        else:
            v_mc, p_fail = joined.v_mc[rows], 1.0 - joined.v_bin[rows]
            rec |= {
                "final_v_mc": _number(v_mc[-1]),
                "min_v_mc": _number(v_mc.min()),
                "max_p_fail": _number(p_fail.max()),
            }
            if rule.drop == "alerted":
                alert = sustained_alerts(p_fail >= rule.threshold, rule.sustain_samples)
                rec["alert_samples"] = int(alert.sum())
                bad = bool(alert.any())
                if bad:  # when a live monitor with this rule would have raised it
                    t = float(f["timestamp"][rows[int(np.argmax(alert))]])
                    rec["first_alert_s"] = round(t, 6)
                    n_on = rec["alert_samples"]
                    why = (
                        f"sustained alert from {t:.1f} s (alerting on {n_on} of {len(rows)} "
                        f"samples, max p_fail {p_fail.max():.2f})"
                    )
                else:
                    why = f"no sustained alert (max p_fail {p_fail.max():.2f})"
            else:
                bad = bool(v_mc[-1] < rule.threshold)
                why = f"final V_mc {v_mc[-1]:.2f} {'<' if bad else '>='} {rule.threshold:g}"
        rec["flagged"] = bad  # the rule's verdict, before the takeover exemption
        if bad and rec["takeover"] and not rule.drop_takeovers:
            bad, why = False, f"{why}; kept: it has takeover frames (--drop-takeovers drops it)"
        rec["decision"], rec["reason"] = ("drop" if bad else "keep"), why
        if not bad:
            rec["new_episode_index"], kept = kept, kept + 1
        records.append(rec)
    return records


def _alert_rule(predictions: Path, threshold: float | None, sustain: int | None):
    """(threshold, where it came from, sustain samples) of the alert rule: vf eval's, from the
    metrics.json beside the predictions, where the options leave them out."""
    import inspect
    import json

    from vfjax.cli.evaluate import eval_
    from vfjax.formats.errors import VfError, reason

    path = predictions.parent / METRICS_FILE
    alert: dict = {}
    if threshold is not None and sustain is not None:
        return threshold, "--threshold", sustain  # nothing to read from vf eval
    if path.is_file():
        try:
            alert = json.loads(path.read_text(encoding="utf-8"))["alert"]
            if not isinstance(alert, dict):
                raise TypeError("not an object")
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise VfError(f"{path}: no alert rule in it ({reason(e)})") from e
    elif threshold is None:
        raise VfError(
            f"{path}: no such file, so no alert threshold: run `vf eval` on the run first, or "
            "pass --threshold"
        )
    source = "--threshold"
    if threshold is None:
        if not isinstance(alert.get("threshold"), int | float):
            raise VfError(
                f"{path}: the alert threshold is {alert.get('threshold')!r} (vf eval had no good "
                "frames to set it on); pass --threshold"
            )
        threshold, source = float(alert["threshold"]), str(path)
    if sustain is None:
        default = inspect.signature(eval_).parameters["sustain"].default
        value = alert.get("sustain_samples", default)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise VfError(f"{path}: sustain_samples is {value!r}, not a count; pass --sustain")
        sustain = value
    return threshold, source, sustain


def _print_decisions(records: list[dict[str, Any]], rule: Rule) -> None:
    """The rule, each episode it flagged (dropped, or kept for its takeovers) or could not
    score, and the totals."""
    if rule.drop == "alerted":
        typer.echo(
            f"drop rule alerted: p_fail >= {rule.threshold:g} for {rule.sustain_samples} "
            f"sample(s) in a row (threshold from {rule.threshold_source})"
        )
    else:
        typer.echo(
            f"drop rule low-progress: final V_mc < {rule.threshold:g} "
            f"(threshold from {rule.threshold_source})"
        )
    for r in records:
        if r["flagged"] or not r["samples"]:
            typer.echo(f"  episode {r['episode_index']}: {r['decision']}: {r['reason']}")
    dropped = [r for r in records if r["decision"] == "drop"]
    n_frames, gone = (sum(r["frames"] for r in rs) for rs in (records, dropped))
    typer.echo(
        f"dropped {len(dropped)} of {len(records)} episodes ({gone} of {n_frames} frames); "
        f"keeping {len(records) - len(dropped)} episodes, {n_frames - gone} frames"
    )


def filter_(
    run: RunArg,
    dataset: Annotated[
        Path,
        typer.Option(help="The LeRobot dataset the run's predictions cover (v3.0 to write one)."),
    ],
    out: Annotated[
        Path,
        typer.Option(help="The new LeRobot dataset (v3.0) to write; the source is never changed."),
    ],
    drop: Annotated[
        str,
        typer.Option(
            help="Which episodes go: alerted (the critic raised a sustained alert in it: p_fail "
            ">= the threshold for --sustain samples in a row) or low-progress (its last V_mc is "
            "below the threshold)."
        ),
    ] = "alerted",
    threshold: Annotated[
        float | None,
        typer.Option(
            help="alerted: the p_fail threshold (default: the one vf eval chose, "
            f"RUN/eval/{METRICS_FILE}); low-progress: the final V_mc (default "
            f"{PROGRESS_THRESHOLD:g})."
        ),
    ] = None,
    sustain: Annotated[
        int | None,
        typer.Option(
            help=f"alerted: samples in a row that make an alert (default: RUN/eval/{METRICS_FILE}'s)."
        ),
    ] = None,
    drop_takeovers: Annotated[
        bool,
        typer.Option(
            help="Also drop episodes with human-takeover frames (kept by default: their "
            "corrections are what intervention-weighted training learns from)."
        ),
    ] = False,
    keep_unscored: Annotated[
        bool,
        typer.Option(help="Keep dataset episodes the predictions lack instead of failing."),
    ] = False,
    dataset_index: DatasetIndex = None,
    dry_run: Annotated[
        bool, typer.Option(help="Print what would be dropped and why; write nothing.")
    ] = False,
    force: Annotated[bool, typer.Option(help="Replace an existing --out dataset.")] = False,
) -> None:
    """Write a new LeRobot dataset without the episodes the critic scores below a threshold,
    with lerobot's own dataset tools, to prune a dataset before training.

    Whole episodes only (docs/weights.md says why; `vf weights --scheme vf-mask` is the
    per-frame answer). Each dropped episode is printed with its reason, and the per-episode
    scores and decisions go to OUT/meta/valueformer_filter.json. Example (drop the rollouts
    with a sustained failure alert at vf eval's threshold):

        vf filter runs/main --dataset DATASET --out DATASET_filtered
    """
    from features.filter import check_out, check_source
    from vfjax.cli.encoder import offline
    from vfjax.formats.errors import VfError
    from vfjax.formats.lerobot import resolve_dataset

    offline()  # lerobot's loader, short of a file, would reach for the Hub and write the source

    if drop not in DROP_RULES:
        near = difflib.get_close_matches(drop, DROP_RULES, n=1)
        fail(
            f"--drop must be one of {', '.join(DROP_RULES)}, got {drop!r}"
            + (f" (did you mean {near[0]}?)" if near else "")
        )
    check(
        threshold is None or 0.0 <= threshold <= 1.0,
        f"--threshold must be in [0, 1], got {threshold}",
    )
    check(sustain is None or sustain >= 1, f"--sustain must be >= 1, got {sustain}")
    root = resolve_dataset(dataset)
    if not dry_run:
        check_out(root, out, force)
        check_source(root)
    predictions, _, _, dataset_index, joined = _join(run, dataset, dataset_index)
    if drop == "alerted":
        thr, source, sustain = _alert_rule(predictions, threshold, sustain)
    else:
        thr = PROGRESS_THRESHOLD if threshold is None else threshold
        source = "default" if threshold is None else "--threshold"
    rule = Rule(
        drop, thr, source, sustain if drop == "alerted" else None, drop_takeovers, keep_unscored
    )
    if joined.missing and not keep_unscored:
        shown = ", ".join(map(str, joined.missing[:20]))
        shown += " ..." if len(joined.missing) > 20 else ""
        raise VfError(
            f"{predictions}: {len(joined.missing)} episode(s) of dataset {root} have no "
            f"predictions: {shown} (pass --keep-unscored to keep them unscored)"
        )
    records = score_episodes(joined, rule)
    _print_decisions(records, rule)
    dropped = [r for r in records if r["decision"] == "drop"]
    n_frames, gone = (sum(r["frames"] for r in rs) for rs in (records, dropped))
    if len(dropped) == len(records):
        fail(f"every episode of dataset {root} would be dropped; nothing to write")
    if dry_run:
        typer.echo("dry run: nothing written")
        return
    report = {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "source": str(root),
        "predictions": str(predictions),
        "dataset_index": int(dataset_index),
        "rule": asdict(rule),
        "n_episodes": len(records),
        "n_dropped": len(dropped),
        "n_frames": n_frames,
        "n_frames_dropped": gone,
        "dropped": [r["episode_index"] for r in dropped],
        "episodes": records,
    }
    from features.filter import write_without_episodes

    n_ep, n_fr = write_without_episodes(
        root, report["dropped"], out, files={REPORT_FILE: report}, force=force
    )
    typer.echo(
        f"wrote {out} (LeRobot v3.0, {n_ep} episodes, {n_fr} frames) and {out / REPORT_FILE}"
    )
