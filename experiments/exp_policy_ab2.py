"""The policy A/B, second version: designed so that a weighting effect can show, and gated so
that the design proves it could before any critic arm is scored (docs/prereg/policy-ab-v2.md).

The first version (experiments/exp_policy_ab.py) stays as it was: its bad frames were
harmless and its positive control (the oracle) failed. Here the post-training data carry a
systematic, harmful mistake, `vf sim`'s freeze kind (where the cube starts at x >= 0.10 m the
base policy freezes after the lift for 5 to 7 s, then an operator carries the cube), and the
policy is a competent one at this budget (features/policy_state.py; ACT with --policy act).

Steps, each skipped when its output exists (an interrupted run continues; --force restarts):

  prereg   OUT/prereg.json: the design, written before any gate trial; a resumed run must
           register the same design (else exit 2); the report prints its SHA-256
  data     the post-training set (vf sim's generator, --post-mix), its companion dataset with
           the cube's pose (features.sim.closed_loop.policy_dataset)
  gates    arms trained before any critic output exists: clean-only (takeover-free episodes),
           uniform, iwr, oracle (0 exactly on the frozen frames); seeds x shared poses;
           OUT/gate.json (features.policy_gates.evaluate_gates). A failed gate stops here:
           no critic is trained, the report says which gate failed and why
  critic   (only once gate.json says passed) vf sim for the critic's set (the freeze kind
           among its kinds), vf extract, vf train, vf eval on the post-training set
  scored   vf weights for vf-mask, soft, awr (its horizon 1.7 s at the dataset's fps, the
           paper's); oracle-late50 (0 on the later half of each freeze); their policies, trials
  report   per arm completion, time to success, deadlocks, catastrophic, repeat grasps; the
           primary vf-mask vs IWR by exact McNemar and the seed sign-flip test, the secondary
           arms Holm-adjusted, conditional exact intervals, per-seed tables

    python experiments/exp_policy_ab2.py --out OUT [--policy state|act] [--seeds 0 1 2 3 4 5 6 7]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)
from experiments import exp_policy_ab as V1
from features import policy_gates as G
from vfjax.pipeline import fmt, table, write_report

TASK = "transfer-cube"
ARMS = (*G.GATE_ARMS, *G.SCORED_ARMS)
VF_SCHEMES = ("vf-mask", "soft", "awr")  # vf weights' schemes among the scored arms
SECONDARY = ("soft", "awr", "oracle-late50")
CRITIC_MIX = "expert=2,clean=2,retry=2,collapse=2,stuck=1,takeover=2,freeze=2"
# What the pre-registration fixes: every argument but where the run goes and how fast.
NOT_REGISTERED = {"out", "force", "jobs", "threads", "device", "sim_workers", "pilot"}
# The pilot before registration: it may choose only the step count, the smallest of these at
# which the oracle arm completes PILOT_TARGET of its trials, with seeds and a pose stream of its
# own (trial seed + PILOT_POSES), the oracle arm alone.
PILOT_STEPS = (6000, 10000, 20000)
PILOT_SEEDS = (100, 101)
PILOT_POSES = 1000
PILOT_TARGET = 0.85
# What the registered run must share with its pilot: the data (which it reuses from the pilot's
# OUT), the policy but for its step count, the trials' count and time limit.
PILOT_SHARED = ("policy", "post_episodes", "post_mix", "data_seed", "fps", "height", "width",
                "vcodec", "batch_size", "trials", "max_s")  # fmt: skip


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    a = p.add_argument
    a("--out", type=Path, required=True, help="experiment directory")
    a("--policy", choices=("state", "act"), default="state",
      help="state: the 3 x 256 chunk MLP (features/policy_state.py); act: lerobot's ACT")  # fmt: skip
    a("--post-episodes", type=int, default=36, help="post-training set")
    a("--post-mix", default="freeze=2,expert=1", help="its kinds (vf sim --mix)")
    a("--critic-episodes", type=int, default=32, help="the critic's annotated set")
    a("--critic-mix", default=CRITIC_MIX, help="its kinds (vf sim --mix)")
    a("--data-seed", type=int, default=26, help="seed of the critic set (+0) and post set (+1)")
    a("--fps", type=int, default=10)
    a("--height", type=int, default=120)
    a("--width", type=int, default=160)
    a("--vcodec", default="libsvtav1", help="the post set's video codec (vf sim --vcodec)")
    a("--encoder", choices=("efficientnet-lite0", "dinov3"), default="efficientnet-lite0",
      help="the critic's encoder: the pretrained EfficientNet-Lite0 that installs with the "
      "package, or DINOv3 (random-initialised ViT-S/16 unless --weights)")  # fmt: skip
    a("--resolution", type=int, help="vf extract's encoder resolution (default: the frames' "
      "height rounded up to 32 px for efficientnet-lite0, 32 for a random DINOv3)")  # fmt: skip
    a("--weights", type=Path, help="real DINOv3 weights for vf extract (--encoder dinov3)")
    a("--critic-epochs", type=int, default=40)
    a("--policy-steps", type=int, default=6000)
    a("--batch-size", type=int, default=64)
    a("--seeds", type=int, nargs="+", default=list(range(8)), help="policy seeds per arm")
    a("--trials", type=int, default=25, help="shared initial poses per policy")
    a("--trial-seed", type=int, default=2026, help="seed of the pose stream")
    a("--max-s", type=float, default=36.0, help="time limit of a trial")
    a("--device", default="cpu", help="torch device for ACT")
    a("--threads", type=int, default=1, help="torch CPU threads per policy")
    a("--jobs", type=int, default=2, help="policies trained and tried at once")
    a("--sim-workers", type=int, default=2, help="processes simulating the post set")
    a("--pilot", action="store_true", help="only the pilot (before registration): choose the "
      "step count with the oracle arm, write OUT/pilot.json")  # fmt: skip
    a("--force", action="store_true", help="start over: OUT is moved aside to "
      "OUT.superseded-TIME when it holds a registration, gate or pilot record (every run is "
      "reported), else deleted")  # fmt: skip
    args = p.parse_args(argv)
    if args.weights is not None and args.encoder != "dinov3":
        p.error("--weights are DINOv3's: give --encoder dinov3 with them")
    if args.resolution is None:
        lite = args.encoder == "efficientnet-lite0"
        args.resolution = -(-args.height // 32) * 32 if lite else 32
    if len(args.seeds) != len(set(args.seeds)) or args.trials < 1 or args.policy_steps < 1:
        p.error("--seeds must be distinct; --trials and --policy-steps at least 1")
    from features.sim.episodes import parse_mix

    for flag, text in (("--post-mix", args.post_mix), ("--critic-mix", args.critic_mix)):
        try:  # before it is registered, not after the first step fails on it
            parse_mix(text)
        except ValueError as e:
            p.error(f"{flag}: {e}")
    return args


def prereg(args) -> dict:
    """The design, as registered before any gate trial."""
    from features import policy_state as S
    from features.sim import episodes as E

    design = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k not in NOT_REGISTERED}  # fmt: skip
    size = (S.size_dict(S.StateChunkSize(steps=args.policy_steps, batch_size=args.batch_size))
            if args.policy == "state" else "lerobot ACT, features.policy_ab.PolicySize")  # fmt: skip
    return {
        "version": 2,
        "design": design,
        "freeze": {"region": f"cube x >= {E.FREEZE_REGION_X} m", "seconds": list(E.FREEZE_S)},
        "policy_size": size,
        "pose_stream": f"features.sim.closed_loop.initial_conditions(task, {args.trials}, "
                       f"{args.trial_seed})",
        "gate_arms": list(G.GATE_ARMS), "scored_arms": list(G.SCORED_ARMS),
        "gates": asdict(G.Gates()),
        "primary": f"{G.PRIMARY} vs {G.CONTROL}: completion, exact McNemar on the pooled pairs "
                   "at alpha 0.05, a win only if the seed sign-flip test also gives p < 0.05",
        "secondary": f"{', '.join(SECONDARY)} vs {G.CONTROL}: exact McNemar, Holm-adjusted",
        "pilot": _pilot_record(args),
        "endpoints": ["completion", "time to success", "deadlock (motionless >= 5 s after the "
                      "lift)", "catastrophic (at most stage 1)", "repeat grasps on the cube"],
    }  # fmt: skip


def _pilot_record(args) -> dict | None:
    path = args.out / "pilot.json"
    return json.loads(path.read_text()) if path.exists() else None


def pilot_conflicts(pilot: dict, args) -> list[str]:
    """Why the registered run `args` may not follow this pilot (pilot.json): a shared setting
    that differs, or a pose stream or policy seed the pilot used; empty if none."""
    out = _pilot_changes(pilot, args)
    if pilot.get("trial_seed") == args.trial_seed:
        out.append(f"the pose stream (--trial-seed {args.trial_seed}) is the pilot's")
    if same := sorted(set(pilot.get("seeds", ())) & set(args.seeds)):
        out.append(f"policy seed(s) {', '.join(map(str, same))} are the pilot's")
    return out


def _pilot_changes(pilot: dict, args) -> list[str]:
    ran = pilot.get("design")
    if not isinstance(ran, dict):
        return ["the pilot records no design"]
    return [f"--{k.replace('_', '-')} {ran.get(k)} in the pilot, {getattr(args, k)} here"
            for k in PILOT_SHARED if ran.get(k) != getattr(args, k)]  # fmt: skip


def run_pilot(args, steps: V1.Steps, data, sidecars) -> dict:
    """The oracle arm at each of PILOT_STEPS (ascending, stopping at the first that reaches
    PILOT_TARGET) on the pilot's seeds and pose stream; OUT/pilot.json."""
    from features.sim.closed_loop import initial_conditions

    objects = initial_conditions(TASK, args.trials, args.trial_seed + PILOT_POSES)
    runs, chosen = [], None
    for n in PILOT_STEPS:
        sub = argparse.Namespace(**{**vars(args), "policy_steps": n, "seeds": list(PILOT_SEEDS),
                                    "out": args.out / "pilot" / f"steps{n}"})  # fmt: skip
        recs = run_arms(sub, data["state"], sidecars, ("oracle",), objects)["oracle"]
        ok = [t["success"] for r in recs for t in r["trials"]]
        runs.append({"steps": n, "completed": int(sum(ok)), "trials": len(ok),
                     "train_s": [r["train_s"] for r in recs]})  # fmt: skip
        print(f"[pilot] oracle at {n} steps: {sum(ok)}/{len(ok)}", flush=True)
        if sum(ok) >= PILOT_TARGET * len(ok):
            chosen = n
            break
    rec = {"arm": "oracle", "seeds": list(PILOT_SEEDS), "trial_seed": args.trial_seed + PILOT_POSES,
           "target": PILOT_TARGET, "runs": runs, "chosen_steps": chosen,
           "design": {k: getattr(args, k) for k in PILOT_SHARED}}  # fmt: skip
    (args.out / "pilot.json").write_text(json.dumps(rec, indent=1) + "\n")
    return rec


# -- data and weights -------------------------------------------------------------------------


def make_data(args, steps: V1.Steps) -> dict[str, Path]:
    from features.sim import generate
    from features.sim.closed_loop import policy_dataset

    d = args.out / "data"
    post, state = d / "post", d / "post-state"
    if not post.exists():
        print(f"[sim-post] {args.post_episodes} episodes, mix {args.post_mix}", flush=True)
        steps.timed("sim-post", generate.generate, TASK, post, args.post_episodes,
                    seed=args.data_seed + 1, mix=generate.parse_mix(args.post_mix), fps=args.fps,
                    camera_hw=(args.height, args.width), vcodec=args.vcodec,
                    workers=max(1, min(args.sim_workers, args.post_episodes)))  # fmt: skip
    if not state.exists():
        print("[post-state] the post-training episodes again, with the cube's pose", flush=True)
        steps.timed("post-state", policy_dataset, post, state)
    return {"post": post, "state": state, "critic": d / "critic"}


def freeze_masks(post: Path, frames: dict) -> dict[str, np.ndarray]:
    """Per companion frame: inside a freeze (its onset to the takeover), and in its later half."""
    from features.sim.closed_loop import read_sim_record

    rec = read_sim_record(post)
    fps = int(rec["fps"])
    by_ep = {int(r["episode"]): r for r in rec["episodes"]}
    frozen = np.zeros(len(frames["index"]), bool)
    late = np.zeros_like(frozen)
    for e in np.unique(frames["episode_index"]):
        rows = np.flatnonzero(frames["episode_index"] == e)
        t = np.arange(len(rows)) / fps
        for m in by_ep[int(e)]["mistakes"]:
            if m["cause"] != "freeze" or m["takeover"] is None:
                continue
            a, z = m["start_s"], m["takeover"][0]
            inside = (t + 1.0 / fps > a) & (t < z)
            frozen[rows[inside]] = True
            late[rows[inside & (t + 1.0 / fps > (a + z) / 2)]] = True
    return {"freeze": frozen, "late": late}


def gate_weights(args, frames, masks, fmasks) -> dict[str, Path]:
    """The gate arms' sidecars (no critic): clean-only, uniform, iwr, oracle; and the scored
    oracle-late50. IWR's takeover weight on the takeover frames of iwr, oracle and
    oracle-late50; uniform is 1 everywhere, clean-only 0 on every frame of a takeover episode."""
    from vfjax.weights import iwr

    wdir = args.out / "weights"
    wdir.mkdir(parents=True, exist_ok=True)
    take = masks["takeover"]
    base = iwr(take, episode=frames["episode_index"])
    hil_episode = np.isin(frames["episode_index"], np.unique(frames["episode_index"][take]))
    w = {
        "clean-only": np.where(hil_episode, 0.0, 1.0),
        "uniform": np.ones(len(take)),
        "iwr": base,
        "oracle": np.where(masks["bad"], 0.0, base),
        "oracle-late50": np.where(fmasks["late"], 0.0, base),
    }
    paths = {}
    for k, v in w.items():
        paths[k] = wdir / f"{k}.parquet"
        if not paths[k].exists():
            V1.write_weights(paths[k], frames, v)
    return paths


def critic_weights(args, steps: V1.Steps, data, held_out: Path) -> dict[str, Path]:
    wdir = args.out / "weights"
    paths = {s: wdir / f"{s}.parquet" for s in VF_SCHEMES}
    steps.vf(*[(f"weights-{s}", ["weights", str(held_out / "predictions.parquet"), "--dataset",
                                 str(data["state"]), "--dataset-index", "0", "--scheme", s,
                                 "--out", str(paths[s])], paths[s])
               for s in VF_SCHEMES])  # fmt: skip
    return paths


# -- policies and trials ----------------------------------------------------------------------

_SAMPLES: dict = {}


def run_arm(args, state_root: Path, sidecar: Path, arm: str, seed: int, objects) -> dict:
    """Train one policy of `arm` and run its trials; the record is cached in OUT/trials."""
    import torch

    from features import policy_ab as P
    from features import policy_state as S
    from features.sim.closed_loop import run_trials

    path = args.out / "trials" / f"{arm}-seed{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    torch.set_num_threads(args.threads)
    log = lambda m: print(f"  {arm} seed {seed}: {m}", flush=True)  # noqa: E731
    if args.policy == "state":
        size = S.StateChunkSize(steps=args.policy_steps, batch_size=args.batch_size)
        if "state" not in _SAMPLES:  # once per process
            ds, meta = S.open_dataset(state_root, size)
            _SAMPLES["state"] = (P.materialise(ds), meta)
        samples, meta = _SAMPLES["state"]
        w = P.weights_by_index(sidecar, samples["index"])
        trained = S.train_state_policy(meta, samples, w, size, seed, log)
        policy, loss, seconds, size_rec = (S.closed_loop_fn(trained), trained.history,
                                           trained.seconds, S.size_dict(size))  # fmt: skip
    else:
        size = P.PolicySize(steps=args.policy_steps, batch_size=args.batch_size)
        if "act" not in _SAMPLES:
            _SAMPLES["act"] = P.materialise(P.open_dataset(state_root, size.chunk_size))
        samples = _SAMPLES["act"]
        w = P.weights_by_index(sidecar, samples["index"])
        trained = P.train_policy(state_root, samples, w, size, seed, args.device, log)
        policy, loss, seconds, size_rec = (P.closed_loop_fn(trained), trained.history,
                                           trained.seconds, P.size_dict(size))  # fmt: skip
    t0 = time.perf_counter()
    first = seed == args.seeds[0]  # its trial 0 is kept for the rollouts figure
    trials, kept = run_trials(TASK, objects, policy, fps=args.fps, max_s=args.max_s,
                              keep=[0] if first else [])  # fmt: skip
    rec = {
        "arm": arm, "seed": seed, "train_s": round(seconds, 1),
        "trials_s": round(time.perf_counter() - t0, 1), "loss": loss, "policy": size_rec,
        "mean_weight": float(w.mean()), "trials": [t.__dict__ for t in trials],
        # a uniform batch's effective sample size under these weights: (sum w)^2 / sum w^2
        "batch_ess": float(args.batch_size * w.sum() ** 2 / (len(w) * (w**2).sum())),
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    if kept:
        np.savez(path.with_suffix(".trial0.npz"), **kept[0])
    path.write_text(json.dumps(rec) + "\n")
    ok = sum(t.success for t in trials)
    print(f"[policy] {arm} seed {seed}: {ok}/{len(trials)} completed (train {seconds:.0f} s, "
          f"trials {rec['trials_s']:.0f} s)", flush=True)  # fmt: skip
    return rec


def run_arms(args, state_root, sidecars, arms, objects) -> dict[str, list[dict]]:
    jobs = [(a, s) for s in args.seeds for a in arms]  # seeds outermost
    if args.jobs == 1:
        recs = [run_arm(args, state_root, sidecars[a], a, s, objects) for a, s in jobs]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
            futures = [pool.submit(run_arm, args, state_root, sidecars[a], a, s, objects)
                       for a, s in jobs]  # fmt: skip
            recs = [f.result() for f in futures]
    out: dict[str, list[dict]] = {a: [] for a in arms}
    for r in recs:
        out[r["arm"]].append(r)
    return out


# -- the report -------------------------------------------------------------------------------


def arm_rows(records: dict[str, list[dict]], deadlock_s: float) -> list[list]:
    from features.policy_ab import wilson

    rows = []
    for arm, rs in records.items():
        ts = [t for r in rs for t in r["trials"]]
        ok = np.array([t["success"] for t in ts], bool)
        k, n = int(ok.sum()), len(ok)
        lo, hi = wilson(k, n)
        dur = np.array([t["duration_s"] for t in ts])
        dead = np.array([t["still_after_lift_s"] >= deadlock_s for t in ts])
        rows.append([arm, f"{k}/{n}", k / n, f"[{lo:.2f}, {hi:.2f}]",
                     float(dur[ok].mean()) if k else float("nan"), int(dead.sum()),
                     int(sum(t["catastrophic"] for t in ts)),
                     int(sum(t["repeat_grasps_on_object"] > 0 for t in ts)),
                     float(np.mean([r["batch_ess"] for r in rs]))])  # fmt: skip
    return rows


def seed_rows(records: dict[str, list[dict]]) -> list[list]:
    return [[arm, r["seed"], f"{sum(t['success'] for t in r['trials'])}/{len(r['trials'])}",
             r["loss"][-1], r["train_s"], r["trials_s"]]
            for arm, rs in records.items() for r in sorted(rs, key=lambda r: r["seed"])]  # fmt: skip


def figure(path: Path, rows: list[list]) -> None:
    """Completion per arm with its Wilson interval, the paper's on-robot bars beside (Table VI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r[0] for r in rows]
    rate = np.array([r[2] for r in rows])
    ci = np.array([[float(v) for v in r[3].strip("[]").split(",")] for r in rows])
    fig, ax = plt.subplots(figsize=(1.1 * len(rows) + 3, 3.6))
    ax.bar(names, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], capsize=4, color="tab:blue",
           label="this run (Wilson 95 %)")  # fmt: skip
    for v, p in V1.PAPER.items():
        if v in names:
            ax.plot(names.index(v), p["completion"], "k_", ms=26, mew=2)
    ax.plot([], [], "k_", ms=12, mew=2, label="the paper, on robot (n = 20)")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("completion")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def gate_lines(gate: dict) -> list[str]:
    rows = [[name, "passed" if g["passed"] else "**failed**", c["what"], c["value"], c["need"],
             "yes" if c["passed"] else "no"]
            for name, g in gate["gates"].items() for c in g["checks"]]  # fmt: skip
    return [*table(["gate", "result", "check", "value", "needs", "met"], rows), "",
            G.gate_message(gate) + "."]  # fmt: skip


def tests(records: dict[str, list[dict]]) -> tuple[dict, list[list]]:
    out = {a: G.compare(records[a], records[G.CONTROL]) for a in G.SCORED_ARMS if a in records}
    adjusted = G.holm({a: out[a]["mcnemar"]["p"] for a in SECONDARY if a in out})
    rows = []
    for a, r in out.items():
        r["holm_p"] = adjusted.get(a)
        lo, hi = r["interval"]
        rows.append([a, r["variant"], r["control"], r["difference"], f"[{lo:.3f}, {hi:.3f}]",
                     f"{r['mcnemar']['only_variant']}/{r['mcnemar']['only_control']}",
                     r["mcnemar"]["p"], r["sign_flip_p"],
                     "-" if r["holm_p"] is None else r["holm_p"],
                     ("win" if r["win"] else "no win") if a == G.PRIMARY else "-"])  # fmt: skip
    if "oracle" in records:  # the ceiling a null result is placed against (no test of it here)
        r = G.compare(records["oracle"], records[G.CONTROL])
        lo, hi = r["interval"]
        rows.append(["oracle (gate arm)", r["variant"], r["control"], r["difference"],
                     f"[{lo:.3f}, {hi:.3f}]",
                     f"{r['mcnemar']['only_variant']}/{r['mcnemar']['only_control']}",
                     r["mcnemar"]["p"], r["sign_flip_p"], "-", "reference"])  # fmt: skip
    return out, rows


RECORDS = ("prereg.json", "gate.json", "pilot.json")


def clear_out(out: Path) -> Path | None:
    """--force: an OUT that holds a record of a run (RECORDS) is moved aside, never deleted, so
    that an abandoned or failed run stays on record (its path returned); anything else is
    deleted."""
    import shutil

    if not any((out / name).exists() for name in RECORDS):
        shutil.rmtree(out)
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = out.with_name(f"{out.name}.superseded-{stamp}")
    n = 1
    while aside.exists():
        aside, n = out.with_name(f"{out.name}.superseded-{stamp}-{n}"), n + 1
    out.rename(aside)
    return aside


def main(argv=None):
    args = parse(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.force and args.out.exists():
        aside = clear_out(args.out)
        if aside is not None:
            print(f"--force: the earlier run's records kept in {aside}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    steps = V1.Steps(args.out)

    def data_and_weights():
        data = make_data(args, steps)
        frames = V1.frame_table(data["state"])
        masks = V1.truth_masks(data["post"], frames)
        fmasks = freeze_masks(data["post"], frames)
        return data, frames, masks, fmasks, gate_weights(args, frames, masks, fmasks)

    try:
        if args.pilot:
            if (args.out / "prereg.json").exists():
                raise ValueError(
                    f"{args.out / 'prereg.json'} exists: the pilot comes before registration"
                )
            old = _pilot_record(args)  # a pilot again reuses its data and trials: the same one
            if old is not None:
                why = _pilot_changes(old, args)
                if old.get("trial_seed") != args.trial_seed + PILOT_POSES:
                    why.append(f"--trial-seed {old.get('trial_seed') - PILOT_POSES} in the "
                               f"pilot, {args.trial_seed} here")  # fmt: skip
                if why:
                    raise ValueError(f"{args.out / 'pilot.json'}: a pilot with other settings "
                                     f"ran here ({'; '.join(why)}); a new pilot needs a new "
                                     "--out")  # fmt: skip
            data, *_, sidecars = data_and_weights()
            rec = run_pilot(args, steps, data, sidecars)
            print(f"pilot: {json.dumps(rec)}")
            return args.out / "pilot.json"
        pilot = _pilot_record(args)
        if pilot is not None and (why := pilot_conflicts(pilot, args)):
            raise ValueError(f"{args.out / 'pilot.json'}: this run may not follow the pilot: "
                             + "; ".join(why))  # fmt: skip
        if pilot is not None and pilot["chosen_steps"] not in (None, args.policy_steps):
            raise ValueError(f"{args.out / 'pilot.json'} chose {pilot['chosen_steps']} steps, "
                             f"not --policy-steps {args.policy_steps}")  # fmt: skip
        sha = G.register(args.out / "prereg.json", prereg(args))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"[prereg] {args.out / 'prereg.json'} sha256 {sha}", flush=True)
    data, frames, masks, fmasks, sidecars = data_and_weights()

    from features.sim.closed_loop import initial_conditions

    objects = initial_conditions(TASK, args.trials, args.trial_seed)
    t0 = time.perf_counter()
    records = run_arms(args, data["state"], sidecars, G.GATE_ARMS, objects)
    steps.record("gate-policies", time.perf_counter() - t0)
    gate = G.evaluate_gates(records, G.Gates())
    gate_path = args.out / "gate.json"
    G.write_gate(gate_path, gate, sha)
    print(f"[gates] {G.gate_message(gate)}", flush=True)

    results, test_rows, critic_recall = None, [], None
    if gate["passed"]:
        results, test_rows, critic_recall = scored(
            args, steps, data, sidecars, records, objects, masks, fmasks
        )

    body = _body(args, sha, frames, masks, fmasks, gate, records, results, test_rows,
                 critic_recall, steps, time.perf_counter() - t_start)  # fmt: skip
    figure(args.out / "ab.png", arm_rows(records, G.Gates().deadlock_s))
    meta = {"prereg_sha256": sha, "gate": gate, "tests": results, "critic_recall": critic_recall,
            "arms": arm_rows(records, G.Gates().deadlock_s), "per_seed": seed_rows(records),
            "seconds": steps.seconds}  # fmt: skip
    cmd = "python experiments/exp_policy_ab2.py " + " ".join(sys.argv[1:] if argv is None else argv)
    path = write_report(args.out, "Policy A/B in simulation, second version", cmd, body, meta)
    print(f"report: {path}")
    return path


def scored(args, steps: V1.Steps, data, sidecars, records, objects, masks, fmasks):
    """The critic (vf sim, extract, train, eval), its weights and the scored arms' policies and
    trials, then the tests; refused (GateError) unless OUT/gate.json says every gate passed."""
    G.require_passed(args.out / "gate.json")  # the one way into the critic's steps
    held_out = V1.make_critic(args, steps, _critic_data(args, steps, data))
    sidecars.update(critic_weights(args, steps, data, held_out))
    t0 = time.perf_counter()
    records.update(run_arms(args, data["state"], sidecars, G.SCORED_ARMS, objects))
    steps.record("scored-policies", time.perf_counter() - t0)
    results, rows = tests(records)
    # trial 0 of the first seed per arm, rendered, through the critic: its live p_fail (the
    # first version's renderer and figure, which write and read the rollouts at 10 fps)
    curves = V1.rollouts(args, steps, list(ARMS)) if args.fps == 10 else {}
    if curves:
        V1.rollouts_figure(args.out / "rollouts.png", args, curves)
    return results, rows, _recall(sidecars["vf-mask"], masks, fmasks)


def _critic_data(args, steps: V1.Steps, data: dict[str, Path]) -> dict[str, Path]:
    hw = ["--height", str(args.height), "--width", str(args.width)]
    steps.vf(("sim-critic", ["sim", "--task", TASK, "--episodes", str(args.critic_episodes),
                             "--seed", str(args.data_seed), "--mix", args.critic_mix,
                             "--fps", str(args.fps), "--out", str(data["critic"]), *hw],
              data["critic"]))  # fmt: skip
    return data


def _recall(vf_mask: Path, masks, fmasks) -> dict:
    import pyarrow.parquet as pq

    w = pq.read_table(vf_mask, columns=["weight"])["weight"].to_numpy()
    zero = (w == 0) & masks["autonomous"]
    out = {}
    for name, m in (("freeze", fmasks["freeze"]), ("bad", masks["bad"])):
        out[name] = float((zero & m).sum() / m.sum()) if m.any() else float("nan")
    out["precision"] = float((zero & masks["bad"]).sum() / zero.sum()) if zero.any() else None
    return out


def _body(args, sha, frames, masks, fmasks, gate, records, results, test_rows, recall, steps,
          wall) -> list[str]:  # fmt: skip
    n_hil = len(np.unique(frames["episode_index"][masks["takeover"]]))
    pilot = _pilot_record(args)
    ran = (
        ", ".join(f"{r['steps']} steps {r['completed']}/{r['trials']}" for r in pilot["runs"])
        if pilot
        else ""
    )
    lines = [
        f"Pre-registration: `prereg.json`, SHA-256 `{sha}` (written before any gate trial).", "",
        (f"Pilot (before registration; the oracle arm, seeds {pilot['seeds']}, pose stream "
         f"{pilot['trial_seed']}): {ran}; chosen: {pilot['chosen_steps']} steps."
         if pilot else "No pilot was run."), "",
        "## Data", "",
        f"Post-training set: {args.post_episodes} episodes (`--mix {args.post_mix}`, seed "
        f"{args.data_seed + 1}), {len(frames['index'])} frames; episodes with a takeover: "
        f"{n_hil}; {int(masks['takeover'].sum())} takeover frames, "
        f"{int(fmasks['freeze'].sum())} frozen frames (the oracle's zeros: "
        f"{int(masks['bad'].sum())} bad frames in all).", "",
        "## Gates (before any critic output)", "",
        *gate_lines(gate), "",
        *table(["arm", "completed", "rate", "Wilson 95 %", "mean s to success",
                f"deadlocks (>= {G.Gates().deadlock_s:g} s still)", "catastrophic",
                "repeat grasps on the cube", f"batch ESS (of {args.batch_size})"],
               arm_rows(records, G.Gates().deadlock_s)), "",
    ]  # fmt: skip
    if results is None:
        lines += ["The gates failed: no critic was trained and no critic arm was scored.", ""]
    else:
        lines += [
            "## Scored arms against IWR", "",
            f"vf-mask's zeros cover {fmt(recall['freeze'])} of the frozen frames (recall), "
            f"precision {fmt(recall['precision'])} against all bad frames.", "",
            *table(["arm", "rate", "IWR", "difference", "conditional exact 95 %",
                    "only arm/only IWR", "McNemar p", "sign-flip p", "Holm p", "primary"],
                   test_rows), "",
        ]  # fmt: skip
    lines += ["![completion per arm](ab.png)", ""]
    if (args.out / "rollouts.png").exists():
        lines += ["![one rollout per arm with the critic's p_fail](rollouts.png)", ""]
    lines += [
        "Per seed:", "",
        *table(["arm", "seed", "completed", "final loss", "train s", "trials s"],
               seed_rows(records)), "",
        f"Wall time of this invocation {wall:.0f} s; steps: "
        + ", ".join(f"{k} {v:.0f}" for k, v in steps.seconds.items()) + ".",
    ]  # fmt: skip
    return lines


if __name__ == "__main__":
    main()
