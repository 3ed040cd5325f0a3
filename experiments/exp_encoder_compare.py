"""Two exp_hil.py runs on the same episodes with different encoders, side by side, paired.

Reads each run's summary.json (exp_hil.py's output: the deployed ensemble's held-out figures
and its per-onset-episode matches), checks that both scored the same held-out episodes, and
prints a markdown table of the ensemble's AP, AUROC and takeover counts, the per-onset-episode
figures with their bootstrap intervals, and the paired test of "flagged before the onset" over
the same onset episodes (exact McNemar on the discordant episodes, two-sided;
`features.policy_ab.mcnemar_exact`). docs/prereg/pretrained-encoder.md fixes the design.

    python experiments/exp_encoder_compare.py --run random=OUT_A --run efficientnet-lite0=OUT_B
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from features.policy_ab import mcnemar_exact


def load(path: Path) -> dict:
    return json.loads((path / "summary.json").read_text())


def cell(d: dict, spec: str = ".2f") -> str:
    est, lo, hi = d["estimate"], d["low"], d["high"]
    if est is None or not math.isfinite(est):
        return "n/a"
    return f"{est:{spec}}" + (f" [{lo:{spec}}, {hi:{spec}}]" if math.isfinite(lo) else "")


def compare(runs: dict[str, dict]) -> list[str]:
    names = list(runs)
    heldout = {n: sorted(r["heldout"]) for n, r in runs.items()}
    if len({tuple(h) for h in heldout.values()}) != 1:
        raise SystemExit(f"the runs held out different episodes: {heldout}")
    lines = ["| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]

    def row(label, values):
        lines.append(f"| {label} | " + " | ".join(values) + " |")

    ens = {n: next(iter(r["ensemble"].values())) for n, r in runs.items()}
    for key, label in (("average_precision", "AP"), ("auroc", "AUROC")):
        vals = []
        for n in names:
            d, ci = ens[n]["detection"], (ens[n].get("ci") or {}).get(key) or {}
            lo, hi = ci.get("low"), ci.get("high")
            vals.append(f"{d[key]:.3f}" + (f" [{lo:.3f}, {hi:.3f}]" if lo is not None else ""))
        row(f"ensemble held-out {label}", vals)
    row("takeovers flagged before (the paper's count)",
        [f"{ens[n]['detection']['paper_detected_before_takeover_share']:.2f}" for n in names])  # fmt: skip
    s = {n: r["onset_summary"] for n, r in runs.items()}
    row("onset episodes", [str(s[n]["episodes"]) for n in names])
    row("flagged before the onset", [cell(s[n]["before_share"]) for n in names])
    row("flagged within the window", [cell(s[n]["flagged_share"]) for n in names])
    row("median lead of the flagged (s)", [cell(s[n]["median_lead_s"]) for n in names])
    lines.append("")
    a, b = names[:2]
    by_ep = {n: {o["episode"]: o for o in runs[n]["onset_episodes"]} for n in (a, b)}
    eps = sorted(by_ep[a])
    if sorted(by_ep[b]) != eps:
        raise SystemExit("the runs' onset episodes differ")
    before_a = np.array([by_ep[a][e]["before"] for e in eps], bool)
    before_b = np.array([by_ep[b][e]["before"] for e in eps], bool)
    test = mcnemar_exact(before_a, before_b)
    lines.append(
        f"Paired over the {len(eps)} onset episodes ({', '.join(map(str, eps))}): flagged "
        f"before the onset by {b} only {int((before_b & ~before_a).sum())}, by {a} only "
        f"{int((before_a & ~before_b).sum())}, by both {int((before_a & before_b).sum())}; "
        f"difference {before_b.mean() - before_a.mean():+.2f}, exact McNemar p = {test['p']:.3g}."
    )
    lines.append("")
    lines.append("| episode | onset (s) | " + " | ".join(f"lead, {n} (s)" for n in (a, b)) + " |")
    lines.append("|---|---|---|---|")
    for e in eps:
        leads = []
        for n in (a, b):
            lead = by_ep[n][e]["lead_s"]
            leads.append(
                "not flagged" if lead is None or not math.isfinite(lead) else f"{lead:+.1f}"
            )
        lines.append(f"| {e} | {by_ep[a][e]['onset']:.1f} | " + " | ".join(leads) + " |")
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="NAME=DIR",
                   help="an exp_hil.py output directory, named (give two)")  # fmt: skip
    args = p.parse_args(argv)
    runs = {}
    for item in args.run:
        name, _, path = item.partition("=")
        runs[name] = load(Path(path))
    if len(runs) != 2:
        raise SystemExit("give two runs: --run NAME=DIR --run NAME=DIR")
    print("\n".join(compare(runs)))


if __name__ == "__main__":
    main()
