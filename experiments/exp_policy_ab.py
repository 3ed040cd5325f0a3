"""Does the critic's weighting make a better policy? The paper's on-robot A/B (its Table VI), in
simulation, closed loop, with paired trials.

Steps (each skipped when its output exists, so an interrupted run continues; --force restarts):

  data     vf sim: the critic's own annotated set (the default mix of kinds) and the policy's
           post-training set: takeover episodes of the flawed scripted policy merged 2:1 with
           expert demonstrations (the replayed base data); a companion dataset of the same
           episodes with the cube's pose (features.sim.closed_loop.policy_dataset)
  critic   vf extract (random-initialised DINOv3 ViT-S/16 unless --weights), vf train on the
           critic set, vf eval on the post-training store (held out: the critic never trained on
           any post-training episode)
  weights  vf weights for iwr, vf-mask, soft, awr; uniform (1 everywhere) and the oracle mask
           (the sim's ground truth: 0 exactly on the bad autonomous frames, 9 on takeovers)
  policy   lerobot's ACT on the companion dataset with each sidecar joined on `index`
           (per-sample weighted loss), several seeds per variant
  trials   every policy in the same MuJoCo scene from the same seeded initial cube poses
  report   completion (Wilson 95 %), per-stage completion, catastrophic trials, repeat-grasps,
           duration; exact McNemar (paired) and Fisher (the paper's) against IWR; figures

    python experiments/exp_policy_ab.py --out OUT [--device cuda] [--trials 50] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from vfjax.pipeline import fmt, table, write_report

VARIANTS = ("uniform", "iwr", "vf-mask", "soft", "awr", "oracle")
SCHEMES = ("iwr", "vf-mask", "soft", "awr")  # vf weights' schemes; the rest are built here
CONTROL = "iwr"
TASK = "transfer-cube"
# Table VI and the A/B figure: completion at n = 20 per arm, catastrophic cells, repeat-picks.
PAPER = {
    "iwr": {"completion": 0.70, "catastrophic": 7, "repeats": 4, "n": 20},
    "vf-mask": {"completion": 0.85, "catastrophic": 2, "repeats": 0, "n": 20},
    "awr": {"completion": 0.85, "catastrophic": 2, "repeats": 0, "n": 20},
}


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="experiment directory")
    p.add_argument("--critic-episodes", type=int, default=32, help="critic's annotated set")
    p.add_argument("--post-episodes", type=int, default=36, help="post-training set (2:1)")
    p.add_argument("--data-seed", type=int, default=16, help="seed of both vf sim sets (+0, +1)")
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--resolution", type=int, default=32, help="vf extract's encoder resolution")
    p.add_argument("--weights", type=Path, help="real DINOv3 weights for vf extract")
    p.add_argument("--critic-epochs", type=int, default=40)
    p.add_argument("--policy-steps", type=int, default=2000)
    p.add_argument("--dim-model", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="policy seeds per variant")
    p.add_argument("--trials", type=int, default=50, help="initial conditions per policy")
    p.add_argument("--trial-seed", type=int, default=1016, help="seed of the initial conditions")
    p.add_argument("--max-s", type=float, default=36.0, help="time limit of a trial")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--device", default="cpu", help="torch device for ACT (cuda on a GPU)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: measured fastest "
                   "with another process on the 2-core machine)")  # fmt: skip
    p.add_argument("--jobs", type=int, default=2, help="policies trained and tried at once")
    p.add_argument("--force", action="store_true", help="delete OUT first")
    return p.parse_args(argv)


class Steps:
    """`vf` steps in subprocesses with their logs in OUT/logs, each skipped when its output
    exists; the seconds of every step, this run's and earlier ones', in OUT/logs/seconds.json."""

    def __init__(self, out: Path):
        self.out = out
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self.file = out / "logs" / "seconds.json"
        self.seconds = json.loads(self.file.read_text()) if self.file.exists() else {}

    def record(self, name: str, seconds: float) -> None:
        self.seconds[name] = round(seconds, 1)
        self.file.write_text(json.dumps(self.seconds, indent=1) + "\n")

    def vf(self, *steps: tuple[str, list[str], Path]) -> None:
        """Run the (name, args, output) steps whose output is missing, all at once."""
        running = []
        for name, args, output in steps:
            if output.exists():
                print(f"[{name}] exists, skipped", flush=True)
                continue
            print(f"[{name}] vf {' '.join(args)}", flush=True)
            log = (self.out / "logs" / f"{name}.log").open("w")
            cmd = [sys.executable, "-m", "vfjax.cli", *args]
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            running.append((name, proc, log, time.perf_counter()))
        failed = []
        for name, proc, log, t0 in running:
            code = proc.wait()
            log.close()
            self.record(name, time.perf_counter() - t0)
            print(f"[{name}] {self.seconds[name]:.0f} s", flush=True)
            if code != 0:
                failed.append(
                    f"step {name} failed (exit {code}):\n"
                    + (self.out / "logs" / f"{name}.log").read_text()[-3000:]
                )
        if failed:
            raise SystemExit("\n".join(failed))

    def timed(self, name: str, fn, *args, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        self.record(name, time.perf_counter() - t0)
        return out


def frame_table(root: Path) -> dict[str, np.ndarray]:
    from vfjax.formats.lerobot import read_frame_table

    t = read_frame_table(root)
    keys = ("index", "episode_index", "frame_index")
    return {**{k: t[k] for k in keys}, "intervention": t["takeover"].astype(bool)}


def truth_masks(post: Path, frames: dict) -> dict[str, np.ndarray]:
    """Per companion frame: takeover, takeover-episode autonomous, bad (ground truth)."""
    from features.sim.closed_loop import bad_frames, read_sim_record

    rec = read_sim_record(post)
    by_ep = {int(r["episode"]): r for r in rec["episodes"]}
    bad = np.zeros(len(frames["index"]), bool)
    hil_ep = np.zeros_like(bad)
    for e in np.unique(frames["episode_index"]):
        rows = frames["episode_index"] == e
        bad[rows] = bad_frames(by_ep[int(e)], int(rows.sum()), int(rec["fps"]))
        hil_ep[rows] = frames["intervention"][rows].any()
    take = frames["intervention"]
    return {"takeover": take, "autonomous": hil_ep & ~take, "bad": bad & ~take}


def write_weights(path: Path, frames: dict, w: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {k: pa.array(frames[k]) for k in ("index", "episode_index", "frame_index")}
    cols["takeover"] = pa.array(frames["intervention"])
    cols["weight"] = pa.array(w.astype(np.float32))
    pq.write_table(pa.table(cols), path)


def make_data(args, steps: Steps) -> dict[str, Path]:
    from features.sim.closed_loop import policy_dataset

    d = args.out / "data"
    hw = ["--height", str(args.height), "--width", str(args.width)]
    critic, post, state = d / "critic", d / "post", d / "post-state"
    steps.vf(
        ("sim-critic", ["sim", "--task", TASK, "--episodes", str(args.critic_episodes),
                        "--seed", str(args.data_seed), "--out", str(critic), *hw], critic),
        ("sim-post", ["sim", "--task", TASK, "--episodes", str(args.post_episodes),
                      "--seed", str(args.data_seed + 1), "--mix", "takeover=2,expert=1",
                      "--out", str(post), *hw], post),
    )  # fmt: skip
    if not state.exists():
        print("[post-state] the post-training episodes again, with the cube's pose", flush=True)
        steps.timed("post-state", policy_dataset, post, state)
    return {"critic": critic, "post": post, "state": state}


def encoder_args(args) -> list[str]:
    """vf extract's encoder flags: `args.encoder` when the caller has one (the second version:
    efficientnet-lite0 by default), else this version's DINOv3 ViT-S/16, random-initialised
    unless --weights gives real weights."""
    if getattr(args, "encoder", "dinov3") == "efficientnet-lite0":
        return ["--encoder", "efficientnet-lite0", "--resolution", str(args.resolution)]
    enc = ["--encoder-weights", str(args.weights)] if args.weights else ["--random-init"]
    return [*enc, "--encoder-size", "vit-s16", "--resolution", str(args.resolution)]


def make_critic(args, steps: Steps, data: dict[str, Path]) -> Path:
    enc = encoder_args(args)
    stores = {name: args.out / "stores" / name for name in ("critic", "post")}
    steps.vf(*[(f"extract-{name}", ["extract", f"{data[name]}=rollout", "--out",
                                    str(stores[name]), *enc], stores[name])
               for name in stores])  # fmt: skip
    view_dim = json.loads((stores["critic"] / "meta.json").read_text())["view_dim"]
    run = args.out / "critic"
    # The demo's settings for a small simulated set (vfjax/cli/demo.py, DemoSize)
    steps.vf(("train", ["train", str(stores["critic"]), "--out", str(run), "--config", "sim-aloha",
                       "--set", f"model.view_dim={view_dim}",
                       "--set", f"train.warmup_epochs={2 if args.critic_epochs > 4 else 1}",
                       "--set", f"train.max_epochs={args.critic_epochs}",
                       "--set", "train.patience=10", "--set", "train.lr=5e-4"],
             run / "assets.json"))  # fmt: skip
    held_out = run / "eval-post"
    steps.vf(("eval-post", ["eval", str(run), "--store", str(stores["post"]), "--annotations",
                            str(data["post"] / "annotations"), "--out", str(held_out),
                            "--n-boot", "0"], held_out / "predictions.parquet"))  # fmt: skip
    return held_out


def make_weights(args, steps: Steps, data, held_out: Path, frames, masks) -> dict[str, Path]:
    wdir = args.out / "weights"
    wdir.mkdir(exist_ok=True)
    paths = {s: wdir / f"{s}.parquet" for s in SCHEMES}
    steps.vf(*[(f"weights-{s}", ["weights", str(held_out / "predictions.parquet"), "--dataset",
                                 str(data["state"]), "--dataset-index", "0", "--scheme", s,
                                 "--out", str(paths[s])], paths[s])
               for s in SCHEMES])  # fmt: skip
    paths["uniform"] = wdir / "uniform.parquet"
    write_weights(paths["uniform"], frames, np.ones(len(frames["index"])))
    oracle = np.where(masks["takeover"], 9.0, np.where(masks["bad"], 0.0, 1.0))
    paths["oracle"] = wdir / "oracle.parquet"
    write_weights(paths["oracle"], frames, oracle)
    return paths


_SAMPLES = {}


def run_variant(args, data, weights, variant: str, seed: int, objects) -> dict:
    """Train one policy and run its trials; the record is cached in OUT/trials."""
    import torch

    from features import policy_ab as P
    from features.sim.closed_loop import run_trials

    path = args.out / "trials" / f"{variant}-seed{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    torch.set_num_threads(args.threads)
    if "samples" not in _SAMPLES:  # once per process
        ds = P.open_dataset(data["state"], P.PolicySize().chunk_size)
        _SAMPLES["samples"] = P.materialise(ds)
    samples = _SAMPLES["samples"]
    size = P.PolicySize(steps=args.policy_steps, dim_model=args.dim_model,
                        dim_feedforward=4 * args.dim_model, batch_size=args.batch_size)  # fmt: skip
    w = P.weights_by_index(weights[variant], samples["index"])
    print(f"[policy] {variant} seed {seed}: training", flush=True)
    trained = P.train_policy(data["state"], samples, w, size, seed, args.device,
                             log=lambda m: print(f"  {m}", flush=True))  # fmt: skip
    t0 = time.perf_counter()
    trials, kept = run_trials(TASK, objects, P.closed_loop_fn(trained), max_s=args.max_s,
                              keep=[0] if seed == args.seeds[0] else [])  # fmt: skip
    rec = {
        "variant": variant, "seed": seed, "train_s": round(trained.seconds, 1),
        "trials_s": round(time.perf_counter() - t0, 1), "loss": trained.history,
        "policy": P.size_dict(size), "mean_weight": float(w.mean()),
        "trials": [t.__dict__ for t in trials],
    }  # fmt: skip
    path.parent.mkdir(exist_ok=True)
    if kept:  # trial 0 of the first seed, for the rollouts figure
        np.savez(path.with_suffix(".trial0.npz"), **kept[0])
    path.write_text(json.dumps(rec) + "\n")
    ok = sum(t.success for t in trials)
    print(f"[policy] {variant} seed {seed}: {ok}/{len(trials)} completed "
          f"(train {trained.seconds:.0f} s, trials {rec['trials_s']:.0f} s)", flush=True)  # fmt: skip
    return rec


def motionless(root: Path, frames: dict) -> np.ndarray:
    """Frames whose action equals the previous frame's (within 1e-4 rad): a pause."""
    import pyarrow.parquet as pq

    t = pq.read_table(sorted((root / "data").rglob("*.parquet")),
                      columns=["index", "action"])  # fmt: skip
    action = np.stack(t["action"].to_numpy(zero_copy_only=False))
    action = action[np.argsort(t["index"].to_numpy())]  # the frame table is sorted by index too
    step = np.abs(np.diff(action, axis=0)).max(axis=1)
    same_episode = frames["episode_index"][1:] == frames["episode_index"][:-1]
    return np.r_[False, (step < 1e-4) & same_episode]


def data_summary(frames, masks, weights: dict[str, Path], still: np.ndarray) -> tuple[list, dict]:
    import pyarrow.parquet as pq

    auto, bad = masks["autonomous"], masks["bad"]
    w = {k: pq.read_table(p, columns=["weight"])["weight"].to_numpy() for k, p in weights.items()}
    flagged = auto & (w["vf-mask"] == 0)
    tp = int((flagged & bad).sum())
    s = {
        "frames": len(frames["index"]), "takeover_frames": int(masks["takeover"].sum()),
        "autonomous_frames_of_takeover_episodes": int(auto.sum()),
        "bad_frames": int(bad.sum()), "bad_share": float(bad.sum() / max(auto.sum(), 1)),
        "critic_flagged": int(flagged.sum()),
        "critic_flagged_share": float(flagged.sum() / max(auto.sum(), 1)),
        "critic_precision": tp / flagged.sum() if flagged.sum() else float("nan"),
        "critic_recall": tp / bad.sum() if bad.sum() else float("nan"),
        "motionless_takeover_frames": int((still & masks["takeover"]).sum()),
    }  # fmt: skip
    take = masks["takeover"]
    rows = []
    for k in VARIANTS:
        if k not in w:
            continue
        p_eff = float(w[k][take].sum() / w[k].sum())
        rows.append([k, float(np.median(w[k][auto])), float(w[k][auto].mean()),
                     float((w[k][auto] == 0).mean()), float(w[k][bad].mean()) if bad.any()
                     else float("nan"), p_eff])  # fmt: skip
    return rows, s


def stats(records: list[dict]) -> tuple[list, list, dict]:
    from features import policy_ab as P

    by = {}
    for r in records:
        by.setdefault(r["variant"], []).append(r)
    for rs in by.values():
        rs.sort(key=lambda r: r["seed"])
    ctrl = by.get(CONTROL)

    def flat(rs, key):
        return np.array([t[key] for r in rs for t in r["trials"]])

    main, per_seed, tests = [], [], {}
    for v, rs in by.items():
        ok = flat(rs, "success").astype(bool)
        n, k = len(ok), int(ok.sum())
        lo, hi = P.wilson(k, n)
        stages = flat(rs, "stages_done")
        dur = flat(rs, "duration_s")
        row = [v, f"{k}/{n}", k / n, f"[{lo:.2f}, {hi:.2f}]"]
        row += [float((stages >= s).mean()) for s in (1, 2, 3, 4)]
        row += [int(flat(rs, "catastrophic").sum()), int((flat(rs, "repeat_grasps") > 0).sum()),
                float(dur[ok].mean()) if k else float("nan")]  # fmt: skip
        if ctrl is not None and v != CONTROL:
            c_ok = flat(ctrl, "success").astype(bool)
            same = [t["objects"] for r in rs for t in r["trials"]] == [
                t["objects"] for r in ctrl for t in r["trials"]]  # fmt: skip
            if not same:
                raise RuntimeError(f"{v} and {CONTROL} trials do not share initial conditions")
            mc = P.mcnemar_exact(c_ok, ok)
            fp = P.fisher(k, n, int(c_ok.sum()), len(c_ok))
            tests[v] = {**mc, "fisher_p": fp}
            row += [f"{mc['only_variant']}/{mc['only_control']}", mc["p"], fp]
        else:
            row += ["-", "-", "-"]
        main.append(row)
        for r in rs:
            s_ok = [t["success"] for t in r["trials"]]
            per_seed.append([v, r["seed"], f"{sum(s_ok)}/{len(s_ok)}", r["loss"][-1],
                             r["train_s"], r["trials_s"]])  # fmt: skip
    return main, per_seed, tests


def figure(path: Path, main: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r[0] for r in main]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    x = np.arange(4)
    width = 0.8 / max(len(main), 1)
    for i, r in enumerate(main):
        a.bar(x + i * width, r[4:8], width, label=r[0])
    a.set_xticks(x + 0.4 - width / 2, ["grasped (1)", "lifted (2)", "handed (3)", "done (4)"])
    a.set_ylabel("share of trials reaching the stage")
    a.set_ylim(0, 1.05)
    a.legend(fontsize=8)
    a.set_title("Per-stage completion (the paper's subtask scores)")
    comp = np.array([r[2] for r in main])
    ci = [tuple(float(v) for v in r[3].strip("[]").split(",")) for r in main]
    err = np.array([[c - lo for c, (lo, _) in zip(comp, ci, strict=True)],
                    [hi - c for c, (_, hi) in zip(comp, ci, strict=True)]])  # fmt: skip
    b.bar(names, comp, yerr=err, capsize=4, color="tab:blue")
    for v, p in PAPER.items():
        if v in names:
            b.plot(names.index(v), p["completion"], "k_", ms=28, mew=2)
    b.set_ylim(0, 1.05)
    b.set_ylabel("completion (Wilson 95 %)")
    b.set_title("Completion; black bars: the paper's on-robot numbers (n = 20)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rollouts(args, steps: Steps, variants: list[str]) -> dict[str, dict]:
    """Trial 0 of the first seed per variant, rendered into a LeRobot dataset, through
    `vf extract` and the critic: per variant its frames' times, V_mc, p_fail and stage."""
    from features.sim.closed_loop import write_rollouts
    from vfjax.eval_run import run_inputs
    from vfjax.predict import predict
    from vfjax.rundir import load_run

    kept = {}
    for v in variants:
        f = args.out / "trials" / f"{v}-seed{args.seeds[0]}.trial0.npz"
        if f.exists():
            kept[v] = dict(np.load(f))
    if not kept:
        return {}
    root = args.out / "data" / "rollouts"
    if not root.exists():
        hw = (args.height, args.width)
        steps.timed("render-rollouts", write_rollouts, root, TASK, list(kept.values()), hw)
    store = args.out / "stores" / "rollouts"
    enc = encoder_args(args)
    steps.vf(("extract-rollouts", ["extract", f"{root}=rollout", "--out", str(store), *enc],
              store))  # fmt: skip
    run = load_run(args.out / "critic")
    fs, stages, anns = run_inputs(run, store_url=str(store), annotation_dirs=[root / "annotations"])
    cols = predict(run, fs, anns, stages.n_stages, other_store=True).columns
    out = {}
    for e, (v, k) in enumerate(kept.items()):
        rows = cols["episode_index"] == e
        out[v] = {"t": cols["timestamp"][rows], "v_mc": cols["v_mc"][rows],
                  "p_fail": cols["p_fail"][rows], **k}  # fmt: skip
    return out


def rollouts_figure(path: Path, args, curves: dict[str, dict]) -> None:
    """Per variant: four frames of the top camera and the critic's curves over the rollout."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from features.sim.closed_loop import render_qpos

    fig, axes = plt.subplots(len(curves), 5, figsize=(15, 2.1 * len(curves)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1, 1, 1, 2.4]})  # fmt: skip
    for i, (v, c) in enumerate(curves.items()):
        picks = np.linspace(0, len(c["qpos"]) - 1, 4).round().astype(int)
        frames = render_qpos(TASK, c["qpos"][picks], (args.height, args.width))
        for j, k in enumerate(picks):
            axes[i, j].imshow(frames[j])
            axes[i, j].set_xticks([]), axes[i, j].set_yticks([])
            axes[i, j].set_title(f"{k / 10:.1f} s", fontsize=7)
        axes[i, 0].set_ylabel(v, fontsize=9)
        ax = axes[i, 4]
        ax.plot(c["t"], c["v_mc"], label="V_mc")
        ax.plot(c["t"], c["p_fail"], label="p_fail", color="tab:red")
        ax.step(np.arange(len(c["stage"])) / 10, c["stage"] / 4, where="post", color="0.5",
                label="stage / 4 (truth)")  # fmt: skip
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("s", fontsize=7)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("One closed-loop rollout per variant (trial 0, first seed): the critic's causal "
                 "predictions every 0.5 s, as a live critic would give them", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    args = parse(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.force and args.out.exists():
        import shutil

        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    steps = Steps(args.out)
    data = make_data(args, steps)
    held_out = make_critic(args, steps, data)
    frames = frame_table(data["state"])
    masks = truth_masks(data["post"], frames)
    weights = make_weights(args, steps, data, held_out, frames, masks)

    from features.sim.closed_loop import initial_conditions

    objects = initial_conditions(TASK, args.trials, args.trial_seed)
    # seeds outermost: an interrupted run has every variant at the first seeds
    jobs = [(v, seed) for seed in args.seeds for v in args.variants]
    todo = [j for j in jobs if not (args.out / "trials" / f"{j[0]}-seed{j[1]}.json").exists()]
    t0 = time.perf_counter()
    if args.jobs == 1:
        records = [run_variant(args, data, weights, v, seed, objects) for v, seed in jobs]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
            futures = [pool.submit(run_variant, args, data, weights, v, seed, objects)
                       for v, seed in jobs]  # fmt: skip
            records = [f.result() for f in futures]
    if todo:
        steps.record("policies", time.perf_counter() - t0)

    if not np.array_equal(np.sort(frames["index"]), frames["index"]):
        raise RuntimeError("the companion dataset's index does not follow its episodes")
    weight_rows, dsum = data_summary(frames, masks, weights, motionless(data["state"], frames))
    main_rows, seed_rows, tests = stats(records)
    figure(args.out / "ab.png", main_rows)
    curves = rollouts(args, steps, list(args.variants))
    if curves:
        rollouts_figure(args.out / "rollouts.png", args, curves)
    shown = list(curves)
    critic_metrics = json.loads((held_out / "metrics.json").read_text())
    det = critic_metrics.get("detection", {})
    wall = time.perf_counter() - t_start
    still = dsum["motionless_takeover_frames"]
    body = [
        "## Design (fixed before any A/B result)", "",
        f"- Critic set: `vf sim --task {TASK} --episodes {args.critic_episodes} --seed "
        f"{args.data_seed}` (default mix), {args.height}x{args.width}; features from "
        + ("the given DINOv3 weights" if args.weights else "a **random-initialised** DINOv3 "
           "ViT-S/16 (no weights here)") + f" at {args.resolution} px; `vf train --config "
        f"sim-aloha`, {args.critic_epochs} epochs at most.",
        f"- Post-training set: `vf sim --episodes {args.post_episodes} --seed "
        f"{args.data_seed + 1} --mix takeover=2,expert=1` (takeover rollouts 2 : 1 expert "
        "demonstrations); the critic's predictions on it are **held out** (it never trained on "
        "any of its episodes). Operator pauses: the sim's operator never idles; its only "
        "motionless frames are the 0.5 s settle after it closes a gripper, part of a grasp the "
        f"base policy's own grasps have too, so none are removed ({still} such frames here).",
        f"- Policy: lerobot ACT (state + cube pose), dim_model {args.dim_model}, chunk 20, "
        f"temporal ensembling 0.01, {args.policy_steps} steps of batch {args.batch_size}, "
        "per-sample weighted loss / mean weight; seeds " + ", ".join(map(str, args.seeds)) + ".",
        f"- Trials: {args.trials} initial cube poses (seed {args.trial_seed}) per policy, the "
        f"same for every variant and seed; time limit {args.max_s:.0f} s.",
        "",
        "## The post-training data", "",
        f"{dsum['frames']} frames, {dsum['takeover_frames']} takeover frames; "
        f"{dsum['autonomous_frames_of_takeover_episodes']} autonomous frames of takeover "
        f"episodes, of which **{dsum['bad_frames']} ({dsum['bad_share']:.1%}) bad** by ground "
        f"truth (a mistake's onset to its takeover). The critic flags "
        f"{dsum['critic_flagged']} ({dsum['critic_flagged_share']:.1%}; `vf-mask`'s zeros): "
        f"precision {fmt(dsum['critic_precision'])}, recall {fmt(dsum['critic_recall'])} against "
        f"the oracle. Held-out critic: AP {fmt(det.get('average_precision'))}, AUROC "
        f"{fmt(det.get('auroc'))}.", "",
        *table(["variant", "median w (auto)", "mean w (auto)", "w = 0 share (auto)",
                "mean w on bad frames", "p_eff"], weight_rows),
        "",
        "## Closed loop", "",
        *table(["variant", "completed", "rate", "Wilson 95 %", "stage 1", "stage 2", "stage 3",
                "stage 4", "catastrophic", "repeat-grasp trials", "mean s to success",
                f"McNemar only variant/only {CONTROL}", "McNemar p", "Fisher p"], main_rows),
        "",
        "Per seed (training noise):", "",
        *table(["variant", "seed", "completed", "final loss", "train s", "trials s"], seed_rows),
        "",
        "Paper (on robot, n = 20 per arm, Fisher p = 0.45): IWR 70 %, vf-mask 85 %, vf-awr 85 %;"
        " catastrophic cells 7 -> 2; repeat-picks 4 -> 0.",
        "",
        "![A/B](ab.png)", "",
        ("![rollouts](rollouts.png)" if shown else ""), "",
        f"Wall time of this invocation {wall:.0f} s; every step's, over the invocations that "
        f"made this directory, {sum(steps.seconds.values()):.0f} s: "
        + ", ".join(f"{k} {v:.0f}" for k, v in steps.seconds.items()) + ". Policies trained "
        f"{args.jobs} at a time; per policy, training and trials in the per-seed table.",
    ]  # fmt: skip
    meta = {"args": {k: str(v) for k, v in vars(args).items()}, "data": dsum, "tests": tests,
            "main": main_rows, "per_seed": seed_rows, "weights": weight_rows,
            "critic_detection": det, "seconds": steps.seconds, "wall_s": wall}  # fmt: skip
    cmd = "python experiments/exp_policy_ab.py " + " ".join(sys.argv[1:] if argv is None else argv)
    path = write_report(args.out, "Policy A/B in simulation (Table VI)", cmd, body, meta)
    print(f"report: {path}")
    return path


if __name__ == "__main__":
    main()
