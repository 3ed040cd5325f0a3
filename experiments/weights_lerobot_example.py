"""Train a policy on a LeRobot dataset with the `vf weights` sidecar (docs/weights.md).

    python experiments/weights_lerobot_example.py                      # self-contained demo
    python experiments/weights_lerobot_example.py DATASET SIDECAR      # your dataset and sidecar

The sidecar is joined on LeRobot's global frame `index`, which every LeRobotDataset item
carries. Two ways to use it, same expected gradient: (a) a weighted loss, each frame's loss
times its weight; (b) torch's WeightedRandomSampler, frames drawn in proportion to their weight
with a plain loss; both through `features.lerobot_weights.SidecarWeights`. The demo builds a tiny dataset (no cameras) with lerobot's own writer in which
the autonomous frames the critic flags carry a wrong action, writes hand-made predictions of a
critic in `vf eval`'s format (`vfjax.formats.predictions.write_predictions`), runs
`vf weights --scheme vf-mask`, and shows that both weighted trainings fit the good action where
unweighted training is pulled toward the bad one. CPU, seconds (most of it importing lerobot).
"""

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from torch.utils.data import DataLoader

from features.lerobot_weights import SidecarWeights
from vfjax.formats.predictions import PREDICTIONS_FILE, write_predictions

FPS, N_EP, N_FRAMES, DIM = 10, 8, 60, 4
GOOD = np.random.default_rng(1).standard_normal((DIM, DIM)).astype(np.float32)
GOOD_T = torch.from_numpy(GOOD)


def sidecar_weights(sidecar: Path, ds: LeRobotDataset) -> tuple[SidecarWeights, torch.Tensor]:
    """(the sidecar's weights by frame index, weight by dataset position); `of` refuses frames
    the sidecar lacks, so the join is one to one."""
    side = SidecarWeights(sidecar)
    per_item = side.of(np.asarray(ds.hf_dataset["index"]))
    if len(side.index) != len(per_item):
        raise SystemExit(f"{sidecar} does not cover the dataset's frames one to one")
    return side, per_item


def train(ds, side, sampler=None, weighted_loss=False, epochs=12, seed=0):
    """A tiny state -> action MLP; `side` gives each frame's weight by its global index."""
    torch.manual_seed(seed)
    d_in, d_out = (ds.meta.features[k]["shape"][0] for k in ("observation.state", "action"))
    policy = torch.nn.Sequential(
        torch.nn.Linear(d_in, 64), torch.nn.GELU(), torch.nn.Linear(64, d_out)
    )
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    loader = DataLoader(ds, batch_size=64, shuffle=sampler is None, sampler=sampler)
    for _ in range(epochs):
        for batch in loader:
            per_frame = ((policy(batch["observation.state"]) - batch["action"]) ** 2).mean(-1)
            # the per-frame weight, looked up by the frame's global index
            loss = (
                side.weighted_mean(per_frame, batch["index"]) if weighted_loss else per_frame.mean()
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
    return policy


def demo(base: Path) -> tuple[Path, Path]:
    """A tiny dataset, a critic's predictions every 0.5 s, and `vf weights` on them."""
    rng = np.random.default_rng(0)
    features = {
        "observation.state": {"dtype": "float32", "shape": (DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (DIM,), "names": None},
        "intervention": {"dtype": "bool", "shape": (1,), "names": None},
    }
    root = base / "dataset"
    ds = LeRobotDataset.create("local/weights-demo", fps=FPS, features=features, root=root)
    rows = []
    for e in range(N_EP):
        takeover = e % 2 == 1  # odd episodes: a mistake at frames 20-34, the operator at 35-44
        for k in range(N_FRAMES):
            s = rng.standard_normal(DIM).astype(np.float32)
            bad, human = takeover and 20 <= k < 35, takeover and 35 <= k < 45
            a = (-1.0 if bad else 1.0) * s @ GOOD
            ds.add_frame({"observation.state": s, "action": a, "intervention": np.array([human]),
                          "task": "demo"})  # fmt: skip
            if k % 5 == 0:  # the critic answers every stride_s = 0.5 s
                v_bin = 0.2 if bad else 0.9
                rows.append((e, e * N_FRAMES + k, k, human, 0.2 + 0.01 * k, v_bin))
        ds.save_episode()
    ds.finalize()
    e, index, k, human, v_mc, v_bin = map(np.asarray, zip(*rows, strict=True))
    write_predictions({
        "episode": e, "dataset": np.zeros_like(e), "episode_index": e, "index": index,
        "frame_index": k, "timestamp": k / FPS, "source": ["hil"] * len(e),
        "split": ["train"] * len(e), "takeover": human, "v_mc": v_mc, "p_fail": 1 - v_bin,
        "v_bin": v_bin, **{c: np.full(len(e), np.nan) for c in ("label_mc", "label_bin")},
        **{c: np.ones(len(e)) for c in ("weight_mc", "mask_bin")},
    }, base / "run" / "eval" / PREDICTIONS_FILE)  # fmt: skip
    sidecar = base / "weights.parquet"
    vf = Path(sys.executable).with_name("vf")
    cmd = [str(vf), "weights", str(base / "run"), "--dataset", str(root), "--scheme", "vf-mask"]
    subprocess.run([*cmd, "--out", str(sidecar)], check=True)
    return root, sidecar


def main():
    tmp = None
    if len(sys.argv) == 3:
        root, sidecar = Path(sys.argv[1]), Path(sys.argv[2])
    else:
        tmp = tempfile.TemporaryDirectory()
        root, sidecar = demo(Path(tmp.name))
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    side, per_item = sidecar_weights(sidecar, ds)
    policies = {
        "unweighted": train(ds, side),
        "weighted loss": train(ds, side, weighted_loss=True),
        "weighted sampler": train(ds, side, sampler=side.sampler(ds)),
    }
    state = torch.as_tensor(np.asarray(ds.hf_dataset["observation.state"]), dtype=torch.float32)
    action = torch.as_tensor(np.asarray(ds.hf_dataset["action"]), dtype=torch.float32)
    for name, policy in policies.items():
        with torch.no_grad():
            pred = policy(state)
        err = ((pred - action) ** 2).mean(-1)
        line = f"{name:17s} weighted MSE {(err * per_item).sum() / per_item.sum():.4f}"
        if tmp is not None:  # the demo knows the good action
            line += f", error against the good action {((pred - state @ GOOD_T) ** 2).mean():.4f}"
        print(line)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
