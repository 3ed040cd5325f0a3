"""What LeRobot's RA-BC gives operator-correction and bad autonomous frames when it reads the
critic's progress, beside the project's own `vf weights` schemes (docs/prereg/rabc-hil.md).

`vf progress` writes the critic's V_mc at every frame as the progress file of lerobot 0.4.4's
RA-BC (`lerobot-train --use_rabc=true`): a frame's weight is 1 where the progress gained over the
next `chunk_size` frames is above `kappa`, a soft ramp between 0 and `kappa`, 0 where progress
is lost. The critic's V_mc dips over the mistakes that end in a takeover; the paper's schemes
floor the takeover frames at w = 9 whatever the value does. This script takes a demo directory
(`vf demo --out DIR`: DIR/dataset, DIR/run with DIR/run/eval/predictions.parquet) and

1. runs `vf progress` and `vf weights --scheme S` (iwr, vf-mask, soft, awr, at their defaults)
   through the `vf` console script into OUT;
2. weights every frame with lerobot's own `RABCWeights` (`_compute_delta`, then
   `_compute_weights`: the raw weights, before the per-batch normalisation) for each head
   (sparse, dense) at each chunk size (ACT's default, and pi0's, pi05's and SmolVLA's, read
   from lerobot's configuration classes), kappa 0.01, lerobot's default epsilon;
3. sorts the frames into classes: takeover frames (the dataset's takeover flag), bad
   autonomous frames of takeover episodes (inside the simulator's mistake intervals,
   DATASET/annotations/intervals.csv), the other autonomous frames of takeover episodes, and
   the frames of takeover-free episodes (inside a mistake interval or not);
4. writes OUT/report.md (rows the classes, columns the arms: the share of frames at weight
   exactly 0, the share below 0.1, the mean weight) and OUT/summary.json.

    python experiments/exp_rabc_hil.py --demo DIR [--out OUT]     # OUT: DIR/rabc-hil

CPU: 27 s on the demo's 32 episodes (9,135 frames) on a 2-core AMD EPYC shared with other
work, most of it starting `vf` five times and importing lerobot and its policy configurations.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from vfjax.pipeline import table, write_report

KAPPA = 0.01  # RA-BC's kappa (lerobot-train's --rabc_kappa default)
HEADS = ("sparse", "dense")
SCHEMES = ("iwr", "vf-mask", "soft", "awr")  # vfjax.weights.SCHEMES, in its order
# lerobot policy configurations whose default chunk_size sets RA-BC's horizon (lerobot-train
# passes the policy's chunk_size to RABCWeights): module, class.
POLICY_CONFIGS = (
    ("lerobot.policies.act.configuration_act", "ACTConfig"),
    ("lerobot.policies.pi0.configuration_pi0", "PI0Config"),
    ("lerobot.policies.pi05.configuration_pi05", "PI05Config"),
    ("lerobot.policies.smolvla.configuration_smolvla", "SmolVLAConfig"),
)
# The frame classes, in the report's order: (key, label). The first five split every frame.
CLASSES = (
    ("takeover", "takeover frames (operator's correction)"),
    ("bad_autonomous_takeover_ep", "bad autonomous, takeover episodes (mistake run-up)"),
    ("other_autonomous_takeover_ep", "other autonomous, takeover episodes"),
    ("bad_takeover_free_ep", "in a mistake interval, takeover-free episodes"),
    ("other_takeover_free_ep", "other, takeover-free episodes"),
)
UNIONS = (("takeover_free_ep", "all frames, takeover-free episodes"),)
UNION_OF = {"takeover_free_ep": ("bad_takeover_free_ep", "other_takeover_free_ep")}
TIME_DECIMALS = 6  # timestamps (float32 in the dataset) and interval ends compared at 1 us


# --------------------------------------------------------------------- pure analysis


def policy_chunk_sizes() -> dict[str, int]:
    """Each policy configuration's default `chunk_size`, read from lerobot's dataclasses."""
    import importlib

    out = {}
    for module, name in POLICY_CONFIGS:
        cls = getattr(importlib.import_module(module), name)
        out[name] = next(f.default for f in dataclasses.fields(cls) if f.name == "chunk_size")
    return out


def read_intervals(path: str | Path) -> dict[int, list[tuple[float, float]]]:
    """Every episode's mistake intervals `[start, end)` (seconds from its first frame) from an
    intervals.csv (docs/annotations.md: `episode, outcome, start_1, end_1, ...`)."""
    out: dict[int, list[tuple[float, float]]] = {}
    with Path(path).open(encoding="utf-8-sig", newline="") as f:
        for row in csv.DictReader(f):
            row = {k.strip().lower(): (v or "").strip() for k, v in row.items() if k}
            if not row.get("episode"):
                continue
            pairs, j = [], 1
            while f"start_{j}" in row:
                a, z = row[f"start_{j}"], row.get(f"end_{j}", "")
                if a and z:
                    pairs.append((float(a), float(z)))
                j += 1
            out[int(row["episode"])] = pairs
    return out


def in_intervals(
    episode_index: np.ndarray, timestamp: np.ndarray, intervals: dict[int, list[tuple]]
) -> np.ndarray:
    """Per frame: inside one of its episode's `[start, end)` intervals."""
    t = np.round(np.asarray(timestamp, np.float64), TIME_DECIMALS)
    inside = np.zeros(len(t), bool)
    for e, pairs in intervals.items():
        sel = episode_index == e
        for a, z in pairs:
            a, z = round(a, TIME_DECIMALS), round(z, TIME_DECIMALS)
            inside |= sel & (t >= a) & (t < z)
    return inside


def frame_classes(
    episode_index: np.ndarray, takeover: np.ndarray, in_mistake: np.ndarray
) -> np.ndarray:
    """Each frame's class key (CLASSES): the takeover flag first; then, in episodes with a
    takeover frame, autonomous frames inside a mistake interval or not; then the frames of
    takeover-free episodes, inside a mistake interval or not."""
    episode_index = np.asarray(episode_index)
    takeover, in_mistake = np.asarray(takeover, bool), np.asarray(in_mistake, bool)
    to_episodes = np.unique(episode_index[takeover])
    to_ep = np.isin(episode_index, to_episodes)
    cls = np.where(
        to_ep,
        np.where(in_mistake, "bad_autonomous_takeover_ep", "other_autonomous_takeover_ep"),
        np.where(in_mistake, "bad_takeover_free_ep", "other_takeover_free_ep"),
    ).astype(object)
    cls[takeover] = "takeover"
    return cls


def rabc_frame_weights(
    progress_path: str | Path,
    index: np.ndarray,
    chunk_size: int,
    head_mode: str,
    kappa: float = KAPPA,
) -> dict:
    """lerobot's RA-BC on every frame of `index`: `RABCWeights._compute_delta` per frame and
    `_compute_weights` on the deltas as `compute_batch_weights` casts them (float32), i.e. the
    raw weights before the per-batch normalisation; epsilon is lerobot's default."""
    import torch
    from lerobot.utils.rabc import RABCWeights

    rabc = RABCWeights(
        progress_path, chunk_size=chunk_size, head_mode=head_mode, kappa=kappa,
        device=torch.device("cpu"),
    )  # fmt: skip
    delta = np.array([rabc._compute_delta(int(i)) for i in index], dtype=np.float32)
    weight = np.asarray(rabc._compute_weights(delta), np.float64)
    return {
        "delta": delta,
        "weight": weight,
        "stats": {k: float(v) if isinstance(v, float | np.floating) else v
                  for k, v in rabc.get_stats().items()} | {"epsilon": rabc.epsilon},
    }  # fmt: skip


def endpoints(weight: np.ndarray, cls: np.ndarray) -> dict[str, dict]:
    """Per class (CLASSES and UNIONS): frames, share at weight exactly 0, share below 0.1, mean."""
    weight, cls = np.asarray(weight, np.float64), np.asarray(cls, object)
    out = {}
    for key, _ in (*CLASSES, *UNIONS):
        sel = np.isin(cls, UNION_OF.get(key, (key,)))
        w = weight[sel]
        n = int(sel.sum())
        out[key] = {
            "frames": n,
            "zero_share": float((w == 0).mean()) if n else None,
            "below_0_1_share": float((w < 0.1).mean()) if n else None,
            "mean": float(w.mean()) if n else None,
        }
    return out


def median_deltas(delta: np.ndarray, cls: np.ndarray) -> dict[str, float | None]:
    """Per class (CLASSES and UNIONS): RA-BC's median progress delta."""
    out = {}
    for key, _ in (*CLASSES, *UNIONS):
        d = np.asarray(delta, np.float64)[np.isin(cls, UNION_OF.get(key, (key,)))]
        out[key] = float(np.nanmedian(d)) if len(d) and not np.isnan(d).all() else None
    return out


def by_index(index: np.ndarray, src_index: np.ndarray, values: np.ndarray) -> np.ndarray:
    """`values` (keyed by `src_index`) in the order of `index`; every index must be there."""
    order = np.argsort(src_index)
    pos = np.searchsorted(src_index[order], index)
    pos = np.minimum(pos, len(order) - 1)
    if not np.array_equal(src_index[order][pos], index):
        raise ValueError("the file does not cover the dataset's frames one to one")
    return np.asarray(values)[order][pos]


def cell(e: dict) -> str:
    """A table cell: share at 0 / share below 0.1 / mean weight."""
    if not e["frames"]:
        return "n/a"
    return f"{e['zero_share']:.0%} / {e['below_0_1_share']:.0%} / {e['mean']:.2f}"


def report_table(arms: dict[str, dict[str, dict]]) -> list[str]:
    """Rows the frame classes, columns the arms (each arm: endpoints())."""
    first = next(iter(arms.values()))
    rows = [
        [label, first[key]["frames"], *(cell(a[key]) for a in arms.values())]
        for key, label in (*CLASSES, *UNIONS)
    ]
    return table(["frame class", "frames", *arms], rows)


# --------------------------------------------------------------------- the commands


def vf_exe() -> str:
    exe = Path(sys.executable).with_name("vf")
    return str(exe) if exe.exists() else (shutil.which("vf") or "vf")


def run_vf(args: list[str], log: list[dict]) -> None:
    cmd = [vf_exe(), *args]
    print("$ vf " + " ".join(args), flush=True)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seconds = time.perf_counter() - t0
    print(res.stdout, end="", flush=True)
    log.append({"command": "vf " + " ".join(args), "seconds": round(seconds, 1),
                "output": res.stdout.splitlines()})  # fmt: skip
    if res.returncode != 0:
        raise SystemExit(f"vf {args[0]} failed (exit {res.returncode})")


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--demo", required=True, type=Path, help="a `vf demo --out DIR` directory")
    p.add_argument("--out", type=Path, help="report directory (default DEMO/rabc-hil)")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    from vfjax.formats.lerobot import read_frame_table

    args = parse(argv)
    t0 = time.perf_counter()
    demo = args.demo
    dataset, run = demo / "dataset", demo / "run"
    predictions = run / "eval" / "predictions.parquet"
    intervals_csv = dataset / "annotations" / "intervals.csv"
    for path in (dataset, predictions, intervals_csv):
        if not path.exists():
            raise SystemExit(f"{path} is missing: --demo names a `vf demo --out DIR` directory")
    out = args.out or demo / "rabc-hil"
    out.mkdir(parents=True, exist_ok=True)

    log: list[dict] = []
    progress = out / "progress.parquet"
    run_vf(
        ["progress", str(run), "--dataset", str(dataset), "--out", str(progress), "--force"], log
    )
    sidecars = {s: out / f"weights-{s}.parquet" for s in SCHEMES}
    for s, path in sidecars.items():
        run_vf(["weights", str(run), "--dataset", str(dataset), "--scheme", s, "--out",
                str(path), "--force"], log)  # fmt: skip

    frames = read_frame_table(dataset)
    index, episode, fps = frames["index"], frames["episode_index"], frames["fps"]
    intervals = read_intervals(intervals_csv)
    cls = frame_classes(
        episode, frames["takeover"], in_intervals(episode, frames["timestamp"], intervals)
    )

    chunks = policy_chunk_sizes()
    chunk_policies: dict[int, list[str]] = {}
    for name, c in chunks.items():
        chunk_policies.setdefault(int(c), []).append(name)
    arms: dict[str, dict] = {}
    rabc_stats: dict[str, dict] = {}
    deltas: dict[str, dict] = {}
    for c in sorted(chunk_policies, reverse=True):
        for head in HEADS:
            name = f"RA-BC {head} C={c}"
            r = rabc_frame_weights(progress, index, c, head)
            arms[name] = endpoints(r["weight"], cls)
            rabc_stats[name] = r["stats"] | {"policies": chunk_policies[c], "chunk_s": c / fps}
            deltas[name] = median_deltas(r["delta"], cls)
    sidecar_summaries = {}
    for s, path in sidecars.items():
        side = pq.read_table(path, columns=["index", "weight"])
        w = by_index(index, side["index"].to_numpy(), side["weight"].to_numpy())
        arms[f"vf {s}"] = endpoints(w, cls)
        sidecar_summaries[s] = json.loads(path.with_suffix(".summary.json").read_text())

    n_to_ep = len(np.unique(episode[frames["takeover"]]))
    body = [
        f"Demo: `{demo}`; dataset `{dataset}` ({len(index)} frames, {len(np.unique(episode))} "
        f"episodes, {n_to_ep} with takeover frames, {fps:g} fps); critic `{run}`; "
        f"predictions `{predictions}`; mistake intervals `{intervals_csv}`.",
        "",
        "Each cell: the share of the class's frames at weight exactly 0 / the share below 0.1 / "
        "the mean weight. RA-BC: lerobot 0.4.4's `RABCWeights` on `vf progress`'s file, raw "
        f"weights (before the per-batch normalisation), kappa {KAPPA}, epsilon "
        f"{next(iter(rabc_stats.values()))['epsilon']:g}; C is `chunk_size` in frames ("
        + "; ".join(
            f"{c}: {', '.join(p)}, {c / fps:g} s here"
            for c, p in sorted(chunk_policies.items(), reverse=True)
        )
        + "). vf: `vf weights --scheme S` at its defaults (takeover frames at 9).",
        "",
        *report_table(arms),
        "",
        "## RA-BC's delta statistics and the median delta per class",
        "",
        *table(
            ["arm", "mu", "sigma", *(label for _, label in (*CLASSES, *UNIONS))],
            [
                [n, s["delta_mean"], s["delta_std"], *deltas[n].values()]
                for n, s in rabc_stats.items()
            ],
        ),
        "",
        "## Commands",
        "",
        *table(["command", "seconds"], [[f"`{e['command']}`", e["seconds"]] for e in log]),
        "",
        f"Wall time {time.perf_counter() - t0:.0f} s.",
    ]
    summary = {
        "demo": str(demo),
        "dataset": str(dataset),
        "run": str(run),
        "predictions": str(predictions),
        "intervals": str(intervals_csv),
        "fps": fps,
        "frames": len(index),
        "episodes": len(np.unique(episode)),
        "takeover_episodes": n_to_ep,
        "kappa": KAPPA,
        "policy_chunk_sizes": chunks,
        "classes": dict((*CLASSES, *UNIONS)),
        "arms": arms,
        "rabc": rabc_stats,
        "rabc_median_delta": deltas,
        "vf_weights_summaries": sidecar_summaries,
        "commands": log,
    }
    command = "python experiments/exp_rabc_hil.py " + " ".join(
        str(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    path = write_report(out, "RA-BC on the critic's progress: takeover and bad frames", command,
                        body, summary)  # fmt: skip
    print(f"report: {path}")
    return summary


if __name__ == "__main__":
    main()
