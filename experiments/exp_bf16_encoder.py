"""The paper's bf16 re-validation of the encoder: re-encode a run's store in bf16 and compare.

The paper keeps the offline feature build in float32 and serves with a bf16 encoder; it checked
that choice by re-encoding the held-out set in bf16 and re-running the detector at a matched 5 %
false-positive rate against the float32 reference (cosine mean 0.99994, min 0.99969; AUROC
0.943 -> 0.942, AP 0.818 -> 0.816, median lead 2.4 s unchanged). This script does the same for a
`vf train` run (or a sweep's member run):

1. reads the run's float32 store header (sources, views, stride, features dtype, encoder);
2. re-extracts the same sources with the same settings and `--bf16` into OUT/store-bf16 with
   the real `vf extract` (resumable: a complete OUT/store-bf16 is kept as it is);
3. the cosine similarity of every row and view between the two stores (float32 math);
4. the run evaluated on both stores, on the same episodes, each at its own matched-FPR
   threshold: OUT/eval-float32 and OUT/eval-bf16 (metrics.json, predictions.parquet);
5. OUT/report.md side by side with the paper's numbers, and OUT/summary.json.

    python experiments/exp_bf16_encoder.py --run RUN --out OUT [--episodes val|all] [--n-boot 0]

`--episodes val` (default) evaluates the run's own validation episodes (the paper's held-out
set); `all` every labelled episode of the store. OUT is kept between calls (only the store is
reused; the comparison is redone).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from vfjax.pipeline import Clock, table, write_report

BF16 = "bfloat16-autocast"
STORE_DIR = "store-bf16"
# The paper's numbers (the bf16 paragraph of its serving section): FP32 -> bf16.
PAPER = {
    "cosine_mean": 0.99994,
    "cosine_min": 0.99969,
    "auroc": (0.943, 0.942),
    "average_precision": (0.818, 0.816),
    "median_lead_s": (2.4, 2.4),
}
# (label, DetectionMetrics field) of the comparison table, in its order.
DETECTION_ROWS = (
    ("frame AUROC", "auroc"),
    ("average precision", "average_precision"),
    ("threshold (matched FPR)", "threshold"),
    ("FPR at threshold", "fpr_at_threshold"),
    ("TPR at threshold", "tpr_at_threshold"),
    ("onsets", "onsets"),
    ("detected before onset", "detected_before_share"),
    ("detected (before or within window)", "detected_share"),
    ("median lead (s)", "median_lead_s"),
    ("takeovers", "takeovers"),
    ("detected before takeover", "detected_before_takeover_share"),
    ("median takeover lead (s)", "median_takeover_lead_s"),
    ("detected before takeover (paper's count)", "paper_detected_before_takeover_share"),
    ("median takeover lead, paper's count (s)", "paper_median_takeover_lead_s"),
    ("false alarms", "false_alarms"),
    ("false alarms per minute", "false_alarms_per_minute"),
)
PAPER_COLUMN = {
    "auroc": "0.943 -> 0.942",
    "average_precision": "0.818 -> 0.816",
    "median_lead_s": "2.4 -> 2.4 (unchanged)",
    "paper_median_takeover_lead_s": "2.4 -> 2.4 (unchanged)",
    "detected_before_share": "unchanged at 5 % FPR",
}


class Refused(Exception):
    """A user's error: one line, exit code 2."""


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--run", required=True, type=Path, help="a vf train run (or a sweep member)")
    p.add_argument("--out", required=True, type=Path, help="experiment directory (kept)")
    p.add_argument(
        "--episodes", choices=("val", "all"), default="val",
        help="val: the run's validation episodes; all: every labelled episode",
    )  # fmt: skip
    p.add_argument(
        "--members", type=int, nargs="+", default=None,
        help="score these members of the run as one ensemble (default: all); for exp_hil.py's "
        "deployed 2-seed detector: --members 1 4 of sweep-hil/seq_len-16/chunk-0",
    )  # fmt: skip
    p.add_argument(
        "--heldout-from", type=Path, default=None,
        help="an experiment's summary.json (exp_hil.py, exp_label_ablation.py): score its "
        "'heldout' episodes instead of --episodes (the paper's 24 held-out HIL episodes)",
    )  # fmt: skip
    p.add_argument("--n-boot", type=int, default=0, help="bootstrap resamples in evaluation")
    p.add_argument("--fpr", type=float, default=0.05, help="matched false-positive rate")
    p.add_argument("--batch-size", type=int, default=16, help="vf extract --batch-size")
    p.add_argument("--device", default=None, help="vf extract --device (default: its own)")
    return p.parse_args(argv)


def views_toml(views: list[dict]) -> str:
    """A views file (features/views.py `load_views`) of a store header's views."""
    lines = ["# The views of the float32 store, in its order (exp_bf16_encoder)."]
    for v in views:
        lines += ["", "[[views]]", f'name = "{v["name"]}"', f'camera = "{v["camera"]}"']
        if v.get("box") is not None:
            lines.append("box = [" + ", ".join(repr(float(x)) for x in v["box"]) + "]")
    return "\n".join(lines) + "\n"


def extract_command(meta: dict, out: Path, views: Path, batch_size: int, device) -> list[str]:
    """`vf extract` of the sources of `meta` with its settings, in bf16, into `out`."""
    enc = meta["encoder"]
    cmd = [sys.executable, "-m", "vfjax.cli", "extract"]
    cmd += [f"{s['root']}={s['source']}" for s in meta["sources"]]
    cmd += ["--out", str(out), "--views", str(views), "--bf16"]
    cmd += ["--encoder", enc.get("family") or "dinov3"]  # a store before families: DINOv3
    if enc.get("random_init"):
        cmd += ["--random-init", "--seed", str(enc.get("seed") or 0)]
    else:
        cmd += ["--encoder-weights", str(enc["weights"])]
    if enc.get("size"):
        cmd += ["--encoder-size", enc["size"]]
    cmd += ["--resolution", str(enc["resolution"]), "--stride-s", repr(float(meta["stride_s"]))]
    cmd += ["--features-dtype", meta["features_dtype"], "--batch-size", str(batch_size)]
    if meta.get("skipped"):
        cmd.append("--skip-bad-episodes")
    if device:
        cmd += ["--device", device]
    return cmd


def row_keys(fs) -> np.ndarray:
    """(dataset, episode_index, frame_index) of every row, as one structured array."""
    ep = fs.episodes
    e = np.asarray(fs.read("episode"), np.int64)
    keys = np.empty(fs.n_rows, [("d", "i8"), ("e", "i8"), ("f", "i8")])
    keys["d"] = np.asarray(ep["dataset"], np.int64)[e]
    keys["e"] = np.asarray(ep["episode_index"], np.int64)[e]
    keys["f"] = np.asarray(fs.read("frame_index"), np.int64)
    return keys


def cosine(a, b) -> dict:
    """Per row and view cosine similarity of two stores (float32): overall and per view, on the
    rows both have; whether the rows are the same."""
    ka, kb = row_keys(a), row_keys(b)
    same_rows = len(ka) == len(kb) and bool(np.all(ka == kb))
    if same_rows:
        ia = ib = np.arange(len(ka))
    else:
        _, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    shape = (a.n_views, a.view_dim)
    fa = np.asarray(a.read("features"), np.float32).reshape(-1, *shape)[ia]
    fb = np.asarray(b.read("features"), np.float32).reshape(-1, *shape)[ib]
    num = np.einsum("nvd,nvd->nv", fa, fb)
    den = np.linalg.norm(fa, axis=-1) * np.linalg.norm(fb, axis=-1)
    cos = num / np.maximum(den, np.float32(1e-12))
    names = [v["name"] for v in a.meta["views"]]
    return {
        "same_rows": same_rows,
        "rows_float32": len(ka),
        "rows_bf16": len(kb),
        "rows_compared": len(ia),
        "mean": float(cos.mean()) if cos.size else None,
        "min": float(cos.min()) if cos.size else None,
        "per_view": {
            n: {"mean": float(cos[:, i].mean()), "min": float(cos[:, i].min())}
            for i, n in enumerate(names)
        }
        if cos.size
        else {},
    }


def cos6(x) -> str:
    """A cosine to six decimals (the tables' three would read 1.000)."""
    return "n/a" if x is None else f"{x:.6f}"


def same_episodes(a, b) -> bool:
    """Whether two stores' episode tables name the same episodes in the same order."""
    ea, eb = a.episodes, b.episodes
    return all(
        np.array_equal(np.asarray(ea[c]), np.asarray(eb[c]))
        for c in ("dataset", "episode_index", "n_rows")
    )


def evaluated(run, fs, stages, anns, all_episodes: bool, args, out: Path):
    """The run's metrics on one store (`vfjax.evaluate.evaluate`, the matched-FPR threshold of
    that store's own predictions); metrics.json and predictions.parquet into `out`."""
    from vfjax.eval_run import write_metrics
    from vfjax.evaluate import METRICS_FILE, evaluate
    from vfjax.formats.predictions import PREDICTIONS_FILE
    from vfjax.pipeline import with_split
    from vfjax.predict import members_subset, predict

    pred = predict(run, fs, anns, stages.n_stages, other_store=all_episodes)
    if args.members:
        pred = members_subset(pred, args.members)
    split = "val"
    if args.heldout_from is not None:
        heldout = json.loads(Path(args.heldout_from).read_text())["heldout"]
        pred, split = with_split(pred, heldout, "heldout"), "heldout"
    metrics = evaluate(pred, fpr=args.fpr, n_boot=args.n_boot, split=split)
    out.mkdir(parents=True, exist_ok=True)
    pred.write(out / PREDICTIONS_FILE)
    write_metrics(out / METRICS_FILE, metrics)
    return metrics


def main(argv=None):
    args = parse(argv)
    try:
        return compare(args, argv)
    except Refused as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def compare(args, argv):
    from vfjax.eval_run import run_inputs
    from vfjax.formats.store import encoder_provenance, open_store
    from vfjax.rundir import load_run

    clock = Clock()
    run = load_run(args.run)
    fs32, stages, anns = run_inputs(run)
    meta = fs32.meta
    if meta["encoder"].get("compute_dtype") == BF16:
        raise Refused(
            f"{fs32.url}: the run's store was encoded in bf16 already (compute_dtype {BF16}); "
            "the re-validation needs a float32 store"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    views = out / "views.toml"
    views.write_text(views_toml(meta["views"]))
    store = out / STORE_DIR
    cmd = extract_command(meta, store, views, args.batch_size, args.device)
    print("$ " + " ".join(cmd[1:]), flush=True)
    res = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    print(res.stdout, end="", flush=True)
    if res.returncode != 0:
        raise SystemExit(res.returncode)
    reused = "already complete" in res.stdout
    fs16 = open_store(store)
    enc16 = fs16.meta["encoder"]
    if enc16.get("compute_dtype") != BF16:
        raise Refused(f"{store}: compute_dtype is {enc16.get('compute_dtype')!r}, not {BF16}")

    cos = cosine(fs32, fs16)
    all_episodes = args.episodes == "all"
    same_eps = same_episodes(fs32, fs16)
    if not same_eps:
        if args.heldout_from is not None:
            raise Refused(f"{store}: other episodes than {fs32.url}'s, so --heldout-from's ids "
                          "would name other episodes there")  # fmt: skip
        all_episodes = True  # the run's validation ids would name other episodes there
    _, _, anns16 = run_inputs(run, store_url=str(store))
    m32 = evaluated(run, fs32, stages, anns, all_episodes, args, out / "eval-float32")
    m16 = evaluated(run, fs16, stages, anns16, all_episodes, args, out / "eval-bf16")
    d32, d16 = m32.detection, m16.detection

    rows_line = (
        f"Rows: the same {cos['rows_float32']} rows (episode, frame) in both stores."
        if cos["same_rows"]
        else f"ROWS DIFFER: {cos['rows_float32']} rows in the float32 store, {cos['rows_bf16']} "
        f"in the bf16 one; the cosine is over the {cos['rows_compared']} rows both have"
        + ("" if same_eps else ", and the evaluations over every labelled episode of each")
        + "."
    )
    paper_cos = f"{PAPER['cosine_mean']} / {PAPER['cosine_min']}"
    cos_rows = [["all views", cos6(cos["mean"]), cos6(cos["min"]), paper_cos]]
    cos_rows += [[n, cos6(c["mean"]), cos6(c["min"]), ""] for n, c in cos["per_view"].items()]
    det_rows = [
        [label, getattr(d32, f, None), getattr(d16, f, None), PAPER_COLUMN.get(f, "")]
        for label, f in DETECTION_ROWS
        if hasattr(d32, f)
    ]
    split = "every labelled episode" if all_episodes else "the run's validation episodes"
    if args.heldout_from is not None:
        split = f"the held-out episodes of {args.heldout_from}"
    body = [
        f"Run: `{run.run_dir}` ({run.n_members} member(s), configuration `{run.cfg.name}`).",
        f"float32 store: `{fs32.url}`; encoder: {encoder_provenance(meta['encoder'])}.",
        f"bf16 store: `{store}`"
        + (" (already complete, reused)" if reused else " (extracted now)")
        + f"; encoder: {encoder_provenance(enc16)}.",
        rows_line,
        f"Evaluated on {split} ({m32.episodes.evaluated} float32, {m16.episodes.evaluated} "
        f"bf16), each store at its own matched {args.fpr:.0%} FPR threshold; "
        f"{args.n_boot} bootstrap resamples; wall time {clock}.",
        "",
        "## Cosine similarity, float32 vs bf16 (per row and view)",
        "",
        *table(["view", "mean", "min", "paper (mean / min)"], cos_rows),
        "",
        "## Detection (p_fail), float32 vs bf16",
        "",
        *table(["metric", "float32", "bf16", "paper (FP32 -> bf16)"], det_rows),
        "",
        "The paper's run re-encoded its 24-episode held-out HIL set with a 2-seed ensemble; "
        "it reports detection at the deployed point unchanged, and only a more sensitive "
        "trigger losing one of twenty onset episodes (95 % -> 90 %) at +0.2 false alarms per "
        "minute.",
    ]
    if meta["features_dtype"] != "float32":
        body.append(
            f"Both stores keep their features in {meta['features_dtype']} (the float32 store's "
            "setting), so the cosine includes that rounding on both sides."
        )
    if meta["encoder"].get("compute_dtype") != "float32":
        body.append(
            f"Note: the reference store's encoder ran in {meta['encoder']['compute_dtype']}, "
            "not float32."
        )
    summary = {
        "run": str(run.run_dir),
        "store_float32": fs32.url,
        "store_bf16": str(store),
        "bf16_store_reused": reused,
        "extract_command": cmd[1:],
        "extract_output": res.stdout.splitlines(),
        "episodes": "all" if all_episodes else "val",
        "cosine": cos,
        "detection_rows": det_rows,
        "paper": PAPER,
        "metrics": {"float32": m32.to_dict(), "bf16": m16.to_dict()},
    }
    command = "python experiments/exp_bf16_encoder.py " + " ".join(
        str(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    path = write_report(out, "bf16 encoder re-validation", command, body, summary)
    print(f"report: {path}")
    return summary


if __name__ == "__main__":
    main()
