"""The policy of the A/B: lerobot's own ACT, trained on a LeRobot dataset with per-frame weights
from a sidecar joined on `index`, and the statistics that compare closed-loop variants.

ACT is built the way a LeRobot user builds it: an `ACTConfig` (lerobot.policies.act), the
dataset's features and normalisation statistics through `make_policy` and
`make_pre_post_processors` (lerobot.policies.factory), the action chunks that LeRobotDataset's
`delta_timestamps` define. Its inputs are `observation.state` and
`observation.environment_state` (the objects' poses); no images, so it trains on a CPU.

Weighting is a **per-sample weighted loss** (the paper's form: the weight multiplies each frame's
loss; docs/weights.md (a)): ACT in lerobot 0.4.4 returns only a batch-reduced loss, so
`per_sample_loss` computes ACT's own loss (masked L1 over the chunk plus `kl_weight` times the
VAE's KL) per sample from the policy's model outputs; its batch mean is exactly what
`ACTPolicy.forward` returns (a test checks it). A sample's weight is that of the frame the chunk
starts at. The weighted loss is divided by the mean weight over the training frames, a constant,
so that every variant trains at the same effective step size. A weighted sampler would draw the
9-weighted takeover frames many times per epoch and never draw masked ones: the same expected
gradient, noisier at a fixed step count, and the variants would then differ in how often they
see each frame as well as in how much it counts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.utils.constants import OBS_ENV_STATE as ENV_STATE

REPO_ID = "vfjax/policy-ab"


@dataclass(frozen=True)
class PolicySize:
    """ACT's size and training budget (fixed before any A/B result; see docs/results.md)."""

    chunk_size: int = 20  # actions per chunk: 2 s at 10 fps
    dim_model: int = 128
    n_heads: int = 4
    dim_feedforward: int = 512
    n_encoder_layers: int = 2
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 2
    latent_dim: int = 16
    kl_weight: float = 10.0  # ACT's default
    dropout: float = 0.1
    temporal_ensemble_coeff: float | None = 0.01  # ACT's evaluation setting: a chunk every frame
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip: float = 10.0


def act_config(size: PolicySize, device: str = "cpu"):
    from lerobot.policies.act.configuration_act import ACTConfig

    ensemble = size.temporal_ensemble_coeff
    return ACTConfig(
        chunk_size=size.chunk_size,
        n_action_steps=1 if ensemble is not None else size.chunk_size,
        temporal_ensemble_coeff=ensemble,
        dim_model=size.dim_model,
        n_heads=size.n_heads,
        dim_feedforward=size.dim_feedforward,
        n_encoder_layers=size.n_encoder_layers,
        n_decoder_layers=size.n_decoder_layers,
        n_vae_encoder_layers=size.n_vae_encoder_layers,
        latent_dim=size.latent_dim,
        kl_weight=size.kl_weight,
        dropout=size.dropout,
        optimizer_lr=size.lr,
        optimizer_weight_decay=size.weight_decay,
        pretrained_backbone_weights=None,  # no images, no backbone; nothing to download
        device=device,
        push_to_hub=False,
    )


def open_dataset(root: Path, chunk_size: int):
    """LeRobotDataset with the action chunks ACT trains on."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    deltas = {"action": [k / meta.fps for k in range(chunk_size)]}
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=deltas)


def materialise(ds, check: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    """Every item of the dataset as stacked tensors (state, environment state, action chunk,
    action_is_pad, index), built from the frame table in one pass with LeRobotDataset's chunking
    rule (a chunk running past its episode's end repeats the last action, marked as padding);
    `check` items drawn at random are compared with LeRobotDataset's own `ds[i]` (reading items
    one by one is about 25 ms each here, too slow for every frame)."""
    chunk = len(ds.delta_indices["action"])
    table = ds.hf_dataset.with_format("numpy")
    episode = np.asarray(table["episode_index"])
    index = np.asarray(table["index"])
    state = np.stack(table["observation.state"]).astype(np.float32)
    env = np.stack(table[ENV_STATE]).astype(np.float32)
    action = np.stack(table["action"]).astype(np.float32)
    n = len(index)
    if np.any(np.diff(episode) < 0):
        raise ValueError("the frame table is not ordered by episode")
    last = np.zeros(n, dtype=np.int64)  # each row's episode's last row
    ends = [*np.flatnonzero(np.diff(episode)).tolist(), n - 1]
    start = 0
    for end in ends:
        last[start : end + 1] = end
        start = end + 1
    want = np.arange(n)[:, None] + np.arange(chunk)[None, :]
    pad = want > last[:, None]
    chunks = action[np.minimum(want, last[:, None])]
    out = {
        "observation.state": torch.from_numpy(state),
        ENV_STATE: torch.from_numpy(env),
        "action": torch.from_numpy(chunks),
        "action_is_pad": torch.from_numpy(pad),
        "index": torch.from_numpy(index.astype(np.int64)),
    }
    rng = np.random.default_rng(seed)
    drawn = rng.choice(n, size=min(check, n), replace=False).tolist()
    for i in sorted(set(drawn) | {max(e - chunk // 2, 0) for e in ends[:2]}):  # padded ones too
        item = ds[i]
        for key, value in out.items():
            if not torch.equal(torch.as_tensor(item[key]), value[i]):
                raise RuntimeError(f"item {i}: {key} differs from LeRobotDataset's")
    return out


def weights_by_index(sidecar: Path, index: torch.Tensor) -> torch.Tensor:
    """The sidecar's `weight` for each dataset `index` (float32); every index must be there."""
    import pyarrow.parquet as pq

    t = pq.read_table(sidecar, columns=["index", "weight"])
    idx, w = t["index"].to_numpy(), t["weight"].to_numpy().astype(np.float32)
    lookup = dict(zip(idx.tolist(), w.tolist(), strict=True))
    missing = [int(i) for i in index.tolist() if int(i) not in lookup]
    if missing:
        raise ValueError(
            f"{sidecar}: no weight for {len(missing)} frame(s), e.g. index {missing[0]}"
        )
    out = torch.tensor([lookup[int(i)] for i in index.tolist()], dtype=torch.float32)
    if not torch.isfinite(out).all() or (out < 0).any():
        raise ValueError(f"{sidecar}: weights must be finite and >= 0")
    return out


def per_sample_loss(policy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """ACT's training loss per sample [B]: ACTPolicy.forward's loss before the batch mean."""
    actions_hat, (mu, log_sigma_x2) = policy.model(batch)
    l1 = F.l1_loss(batch["action"], actions_hat, reduction="none")
    l1 = (l1 * ~batch["action_is_pad"].unsqueeze(-1)).mean(dim=(1, 2))
    if not policy.config.use_vae:
        return l1
    kld = (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1)
    return l1 + kld * policy.config.kl_weight


@dataclass
class Trained:
    policy: object
    preprocessor: object
    postprocessor: object
    history: list[float]  # mean weighted loss per 100 steps
    seconds: float


def build_policy(root: Path, size: PolicySize, seed: int, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) from lerobot's factory on the dataset at `root`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(seed)
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    cfg = act_config(size, device)
    # lerobot's features of the dataset: state and object poses in, action out (the reward,
    # success and intervention columns are none of lerobot's policy feature types)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return policy, pre, post


def train_policy(
    root: Path,
    samples: dict[str, torch.Tensor],
    weights: torch.Tensor,
    size: PolicySize,
    seed: int,
    device: str = "cpu",
    log: Callable[[str], None] | None = None,
) -> Trained:
    """ACT trained for `size.steps` steps on `samples` (materialise), each sample's loss times
    its weight; batches drawn uniformly with a generator seeded by `seed`."""
    t0 = time.perf_counter()
    policy, pre, post = build_policy(root, size, seed, device)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=size.lr, weight_decay=size.weight_decay)
    gen = torch.Generator().manual_seed(seed)
    n = len(weights)
    mean_w = float(weights.mean())
    if mean_w <= 0:
        raise ValueError("every training weight is 0")
    history, running = [], []
    for step in range(size.steps):
        rows = torch.randint(n, (size.batch_size,), generator=gen)
        batch = pre({k: v[rows] for k, v in samples.items() if k != "index"})
        w = weights[rows].to(device)
        loss = (per_sample_loss(policy, batch) * w).mean() / mean_w
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), size.grad_clip)
        opt.step()
        running.append(float(loss.detach()))
        if (step + 1) % 100 == 0 or step + 1 == size.steps:
            history.append(float(np.mean(running)))
            running = []
            if log is not None and (step + 1) % 500 == 0:
                log(f"step {step + 1}/{size.steps} loss {history[-1]:.4f}")
    policy.eval()
    return Trained(policy, pre, post, history, time.perf_counter() - t0)


def closed_loop_fn(trained: Trained):
    """The policy as `features.sim.closed_loop.run_trials` calls it: a batch of (state,
    environment state) -> a batch of joint targets. Reset before each batch of trials."""
    trained.policy.reset()

    @torch.no_grad()
    def act(state: np.ndarray, env: np.ndarray) -> np.ndarray:
        obs = {
            "observation.state": torch.from_numpy(state.astype(np.float32)),
            ENV_STATE: torch.from_numpy(env.astype(np.float32)),
        }
        action = trained.policy.select_action(trained.preprocessor(obs))
        return trained.postprocessor(action).numpy()

    return act


# -- statistics -----------------------------------------------------------------------------


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a proportion k / n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> dict:
    """Exact (binomial) McNemar test of paired successes a, b (bool, same trials): b01 trials
    where only b succeeds, b10 where only a does; two-sided p."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError("paired outcomes must have the same shape")
    only_b, only_a = int((~a & b).sum()), int((a & ~b).sum())
    n = only_a + only_b
    # Two-sided exact binomial at 1/2 (symmetric): twice the smaller tail, at most 1.
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    p = 1.0 if n == 0 else min(1.0, 2.0 * tail)
    return {"only_variant": only_b, "only_control": only_a, "p": p}


def fisher(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher's exact p of k1/n1 against k2/n2 (the paper's test): the hypergeometric
    probability of every table with the same margins no likelier than the observed one (the
    rule scipy.stats.fisher_exact uses; written out because the torch install has no scipy)."""
    total, n, k = n1 + n2, n1, k1 + k2

    def pmf(x: int) -> float:
        return math.comb(k, x) * math.comb(total - k, n - x) / math.comb(total, n)

    observed = pmf(k1)
    support = range(max(0, n - (total - k)), min(k, n) + 1)
    return min(1.0, sum(q for x in support if (q := pmf(x)) <= observed * (1 + 1e-7)))


def size_dict(size: PolicySize) -> dict:
    return asdict(size)
