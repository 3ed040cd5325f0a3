"""A small state-based chunk policy in plain torch: the second policy A/B's base policy.

Inputs `observation.state` and `observation.environment_state` (the objects' poses), normalised
by the LeRobot dataset's own statistics (`LeRobotDatasetMetadata.stats`, mean and std); a 3 x 256
ReLU MLP; out, a chunk of 1 s of joint targets (in the action's normalised units). Training:
L1 over the chunk with the padding past an episode's end masked (ACT's reconstruction loss),
AdamW with a linear warm-up and a cosine decay, batches drawn uniformly. Execution: ACT's
temporal ensembling (lerobot's `ACTTemporalEnsembler`, Algorithm 2 of the ACT paper): a chunk
is predicted every frame and the action of a frame is the exp(-m i)-weighted mean of every
chunk's prediction for it, i = 0 the oldest.

The data are the same as ACT's in features/policy_ab.py (LeRobotDataset with action chunks,
`materialise`), and so is the weighting: a sample's loss times the weight of its chunk's first
frame, over the mean weight of the training frames (a constant, so every arm trains at the same
effective step size). ACT stays `features.policy_ab` (the experiment's `--policy act`).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import OBS_ENV_STATE as ENV_STATE

from features import policy_ab as P

STATE = "observation.state"
MIN_STD = 1e-3  # a feature (nearly) constant in the data is scaled as if its std were this


@dataclass(frozen=True)
class StateChunkSize:
    """The policy's size and training budget (fixed by the pre-registration)."""

    chunk_s: float = 1.0  # the chunk's length in seconds; frames = chunk_s * the dataset's fps
    hidden: int = 256
    layers: int = 3  # hidden layers of `hidden` ReLU units
    steps: int = 6000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200  # linear warm-up, then cosine to 0 at `steps`
    grad_clip: float = 10.0
    temporal_ensemble_coeff: float = 0.01  # ACT's evaluation setting

    def chunk(self, fps: int) -> int:
        return max(1, round(self.chunk_s * fps))


class ChunkMLP(torch.nn.Module):
    """(normalised state ++ environment state) [B, D] -> normalised action chunk [B, K, A]."""

    def __init__(self, d_in: int, chunk: int, d_action: int, hidden: int, layers: int):
        super().__init__()
        dims = [d_in] + [hidden] * layers
        mods: list[torch.nn.Module] = []
        for a, b in itertools.pairwise(dims):
            mods += [torch.nn.Linear(a, b), torch.nn.ReLU()]
        mods.append(torch.nn.Linear(dims[-1], chunk * d_action))
        self.net = torch.nn.Sequential(*mods)
        self.chunk, self.d_action = chunk, d_action

    def forward(self, x_BxD: torch.Tensor) -> torch.Tensor:
        return self.net(x_BxD).view(-1, self.chunk, self.d_action)


@dataclass
class Normaliser:
    """Mean and std per key from the dataset's stats.json (std at least MIN_STD)."""

    mean: dict[str, torch.Tensor]
    std: dict[str, torch.Tensor]

    @classmethod
    def from_stats(cls, stats: dict, keys=(STATE, ENV_STATE, "action")) -> Normaliser:
        mean, std = {}, {}
        for k in keys:
            if k not in stats or "mean" not in stats[k] or "std" not in stats[k]:
                raise ValueError(f"the dataset's stats have no mean and std of {k!r}")
            mean[k] = torch.as_tensor(np.asarray(stats[k]["mean"]), dtype=torch.float32)
            std[k] = torch.as_tensor(np.asarray(stats[k]["std"]), dtype=torch.float32)
            std[k] = std[k].clamp_min(MIN_STD)
        return cls(mean, std)

    def inputs(self, state: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        s = (state - self.mean[STATE]) / self.std[STATE]
        e = (env - self.mean[ENV_STATE]) / self.std[ENV_STATE]
        return torch.cat([s, e], dim=-1)

    def action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.mean["action"]) / self.std["action"]

    def unaction(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.std["action"] + self.mean["action"]


def chunk_loss(pred_BxKxA, target_BxKxA, pad_BxK) -> torch.Tensor:
    """Per-sample L1 [B] over the chunk, padded steps counting 0 (ACT's masked L1 reduction)."""
    l1 = (pred_BxKxA - target_BxKxA).abs() * ~pad_BxK.unsqueeze(-1)
    return l1.mean(dim=(1, 2))


def lr_at(step: int, size: StateChunkSize) -> float:
    """The learning rate's factor at `step` (0-based): linear warm-up, then cosine to 0."""
    warm = min(size.warmup_steps, max(size.steps - 1, 0))
    if step < warm:
        return (step + 1) / warm
    span = max(size.steps - warm, 1)
    return 0.5 * (1.0 + math.cos(math.pi * (step - warm) / span))


@dataclass
class TrainedState:
    model: ChunkMLP
    norm: Normaliser
    size: StateChunkSize
    history: list[float]  # mean weighted loss per 100 steps
    seconds: float


def open_dataset(root: Path, size: StateChunkSize):
    """LeRobotDataset at `root` with 1 s action chunks, and its metadata."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(P.REPO_ID, root=root)
    return P.open_dataset(root, size.chunk(meta.fps)), meta


def train_state_policy(
    meta,
    samples: dict[str, torch.Tensor],
    weights: torch.Tensor,
    size: StateChunkSize,
    seed: int,
    log: Callable[[str], None] | None = None,
) -> TrainedState:
    """The chunk MLP trained for `size.steps` on `samples` (policy_ab.materialise of a dataset
    with `size`'s chunk), each sample's loss times its weight over the mean weight."""
    t0 = time.perf_counter()
    n, chunk, d_action = samples["action"].shape
    if chunk != size.chunk(meta.fps):
        raise ValueError(f"samples have chunks of {chunk} frames; the policy's are "
                         f"{size.chunk(meta.fps)} at {meta.fps} fps")  # fmt: skip
    if len(weights) != n:
        raise ValueError(f"{len(weights)} weights for {n} samples")
    mean_w = float(weights.mean())
    if not mean_w > 0:
        raise ValueError("every training weight is 0")
    norm = Normaliser.from_stats(meta.stats)
    x = norm.inputs(samples[STATE], samples[ENV_STATE])
    y = norm.action(samples["action"])
    pad = samples["action_is_pad"]
    torch.manual_seed(seed)
    model = ChunkMLP(x.shape[1], chunk, d_action, size.hidden, size.layers)
    opt = torch.optim.AdamW(model.parameters(), lr=size.lr, weight_decay=size.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, size))
    gen = torch.Generator().manual_seed(seed)
    history, running = [], []
    model.train()
    for step in range(size.steps):
        rows = torch.randint(n, (size.batch_size,), generator=gen)
        loss = (chunk_loss(model(x[rows]), y[rows], pad[rows]) * weights[rows]).mean() / mean_w
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), size.grad_clip)
        opt.step()
        sched.step()
        running.append(float(loss.detach()))
        if (step + 1) % 100 == 0 or step + 1 == size.steps:
            history.append(float(np.mean(running)))
            running = []
            if log is not None and (step + 1) % 1000 == 0:
                log(f"step {step + 1}/{size.steps} loss {history[-1]:.4f}")
    model.eval()
    return TrainedState(model, norm, size, history, time.perf_counter() - t0)


@torch.no_grad()
def predict_chunk(trained: TrainedState, state: np.ndarray, env: np.ndarray) -> torch.Tensor:
    """The action chunks [B, K, 14] (joint targets, unnormalised) for a batch of observations."""
    x = trained.norm.inputs(
        torch.from_numpy(np.asarray(state, np.float32)),
        torch.from_numpy(np.asarray(env, np.float32)),
    )
    return trained.norm.unaction(trained.model(x))


def closed_loop_fn(trained: TrainedState):
    """The policy as `features.sim.closed_loop.run_trials` calls it, a chunk predicted every
    frame and the frame's action from ACT's temporal ensemble; a fresh ensemble per call of this
    function (one batch of trials)."""
    from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

    ensembler = ACTTemporalEnsembler(trained.size.temporal_ensemble_coeff, trained.model.chunk)

    def act(state: np.ndarray, env: np.ndarray) -> np.ndarray:
        return ensembler.update(predict_chunk(trained, state, env)).numpy()

    return act


def size_dict(size: StateChunkSize) -> dict:
    return asdict(size)
