"""The critic's outputs in LeRobot's own training code: every route docs/weights.md shows.

A tiny v3.0 dataset from lerobot's writer (`tests/tiny_lerobot.py`: four episodes, one 64 px
camera, a takeover from frame 12 of the odd episodes) and a hand-made critic in `vf eval`'s
predictions format, answering every 5 frames (0.5 s at 10 fps), whose `V_mc` falls over the
run-up to episode 1's takeover and rises after it (so RA-BC's weights are not all 1):

| route | made by | trained by |
|---|---|---|
| a pruned dataset | `vf filter --drop low-progress` | `lerobot-train --policy.type=act` |
| RA-BC progress | `vf progress` | `lerobot-train --use_rabc=true`, ACT through this project's plugin |
| per-frame weights | `vf weights` | `lerobot-train --policy.sample_weights_path=...`, the same plugin |

Each `lerobot-train` command is the one docs/weights.md shows (read from it, its placeholders
filled in), with flags for a tiny ACT on the CPU appended; each trains a few steps and its
checkpoint loads with lerobot's `from_pretrained` and predicts. In this process, lerobot's own
`update_policy` shows which weights each route applies: RA-BC's (paper Eq. 8-9 over the chunk,
computed here by hand from the progress file) and the sidecar's; and a weighted sampler draws
frames in proportion to the sidecar. The drift checks: the policies docs/weights.md and
`vf progress` name for RA-BC are exactly those whose `forward` takes `reduction` in the
installed lerobot, and plain ACT still does not (when a lerobot release changes either, a test
fails, not a user's training).
"""

from __future__ import annotations

import inspect
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from toy import write_predictions

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "weights.md"
LENGTHS = (20, 25, 30, 20)
CHUNK = 10  # the tiny ACT's chunk_size: RA-BC's delta is taken over it
# A tiny ACT on the CPU, offline (no torchvision weights to download), deterministic per step
TINY_ACT = (
    "--policy.device=cpu --policy.pretrained_backbone_weights=null "
    f"--policy.chunk_size={CHUNK} --policy.n_action_steps={CHUNK} --policy.dim_model=32 "
    "--policy.n_heads=2 --policy.dim_feedforward=64 --policy.n_encoder_layers=1 "
    "--policy.n_decoder_layers=1 --policy.n_vae_encoder_layers=1 --batch_size=4 --steps=2 "
    "--save_freq=2 --log_freq=1 --num_workers=0 --wandb.enable=false --seed=0"
).split()

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")


def v_mc_of(e: int, k: np.ndarray) -> np.ndarray:
    """The hand-made critic's V_mc at frames k of episode e."""
    k = np.asarray(k, np.float64)
    if e == 1:  # falls over the run-up to the takeover at frame 12, then the operator recovers
        return np.where(k <= 10, 0.6 - 0.03 * k, 0.3 + 0.04 * (k - 10))
    if e == 2:  # progress, then lost: ends at 0.2 (below vf filter's low-progress 0.5)
        return np.where(k <= 10, 0.2 + 0.04 * k, 0.6 - 0.02 * (k - 10))
    return 0.2 + 0.03 * k


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny

    base = tmp_path_factory.mktemp("lerobot-train")
    # 64 px: vf filter's lerobot re-encodes a shared video file with SVT-AV1 (more than 16 px)
    root = tiny.write_v30(base / "ds", lengths=LENGTHS, cameras=("cam_high",), size=(64, 64))
    run = base / "run"
    path = write_predictions(run / "eval" / "predictions.parquet", LENGTHS, tiny.takeover)
    t = pq.read_table(path)
    e, k = t["episode_index"].to_numpy(), t["frame_index"].to_numpy()
    v = np.concatenate([v_mc_of(int(ep), k[e == ep]) for ep in np.unique(e)])
    t = t.set_column(t.schema.get_field_index("v_mc"), "v_mc", pa.array(v, pa.float32()))
    pq.write_table(t, path)
    progress = base / "valueformer_progress.parquet"
    sidecar = base / "weights.parquet"
    _vf("progress", run, "--dataset", root, "--out", progress)
    _vf("weights", run, "--dataset", root, "--scheme", "vf-mask", "--out", sidecar)
    return {"base": base, "root": root, "run": run, "progress": progress, "sidecar": sidecar}


def _vf(*args) -> str:
    vf = Path(sys.executable).with_name("vf")
    res = subprocess.run([str(vf), *map(str, args)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


# ------------------------------------------------------------------- the documented commands


def documented(marker: str) -> list[str]:
    """The `lerobot-train` command of docs/weights.md's bash block whose first line is the
    comment `marker`, as arguments (continuation lines joined)."""
    blocks = re.findall(r"```bash\n(.*?)```", DOC.read_text(), flags=re.S)
    found = [b for b in blocks if b.splitlines()[0].strip() == f"# {marker}"]
    assert len(found) == 1, f"docs/weights.md: one bash block starting '# {marker}'"
    text = found[0].replace("\\\n", " ")
    lines = [ln for ln in text.splitlines() if ln.strip().startswith("lerobot-train")]
    assert len(lines) == 1, found[0]
    return shlex.split(lines[0])


def lerobot_train(args: list[str], fill: dict[str, Path], out: Path) -> subprocess.CompletedProcess:
    """Run a documented command with its placeholders filled and the tiny ACT's flags."""
    filled = [
        re.sub("|".join(map(re.escape, fill)), lambda m: str(fill[m.group(0)]), a) for a in args
    ]
    exe = Path(sys.executable).with_name("lerobot-train")
    env = os.environ | {"USE_FLAX": "0", "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(out.parent)}
    cmd = [str(exe), *filled[1:], *TINY_ACT, f"--output_dir={out}"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, " ".join(cmd) + "\n" + res.stdout[-3000:] + res.stderr[-5000:]
    return res


def loads_and_predicts(out: Path, policy_cls, root: Path):
    """The run's last checkpoint, loaded by lerobot, predicts a finite action chunk."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = policy_cls.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    ds = LeRobotDataset("local/ds", root=root)
    item = {k: v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v] for k, v in ds[3].items()}
    chunk = policy.predict_action_chunk(pre(item))
    assert chunk.shape == (1, CHUNK, 4) and torch.isfinite(chunk).all()
    return policy


def test_filtered_dataset_trains_act(data, tmp_path):
    """vf filter -> lerobot-train (plain ACT) on the pruned dataset, which lerobot loads."""
    from lerobot.policies.act.modeling_act import ACTPolicy

    pruned = tmp_path / "ds_filtered"
    said = _vf("filter", data["run"], "--dataset", data["root"], "--out", pruned,
               "--drop", "low-progress", "--threshold", "0.5")  # fmt: skip
    assert "dropped 1 of 4 episodes (30 of 95 frames)" in said, said
    out = tmp_path / "train"
    res = lerobot_train(documented("vf filter, then ACT"), {"DATASET_filtered": pruned}, out)
    assert "dataset.num_frames=65" in res.stdout + res.stderr  # the three kept episodes
    loads_and_predicts(out, ACTPolicy, pruned)


def test_rabc_trains_act_through_the_plugin(data, tmp_path):
    """vf progress -> lerobot-train --use_rabc=true with ACT as `act_weighted`, the command of
    docs/weights.md; lerobot logs the progress deltas it read from the critic's file."""
    import features.lerobot_policy  # noqa: F401  (registers act_weighted for from_pretrained)
    from features.lerobot_policy.modeling_act_weighted import ACTWeightedPolicy

    out = tmp_path / "train"
    fill = {"DATASET/valueformer_progress.parquet": data["progress"], "DATASET": data["root"]}
    res = lerobot_train(documented("RA-BC with ACT, lerobot 0.4.4"), fill, out)
    log = res.stdout + res.stderr
    assert f"Loaded {sum(LENGTHS)} frame progress values" in log, log[-3000:]
    assert f"Chunk size for delta computation: {CHUNK}" in log
    assert "--use_rabc=true" in " ".join(documented("RA-BC with ACT, lerobot 0.4.4"))
    loads_and_predicts(out, ACTWeightedPolicy, data["root"])


def test_sidecar_weights_act_in_lerobot_train(data, tmp_path):
    """vf weights -> lerobot-train with the sidecar on ACT's loss (`act_weighted`)."""
    import features.lerobot_policy  # noqa: F401
    from features.lerobot_policy.modeling_act_weighted import ACTWeightedPolicy

    out = tmp_path / "train"
    fill = {"weights.parquet": data["sidecar"], "DATASET": data["root"]}
    lerobot_train(documented("vf weights, then ACT"), fill, out)
    policy = loads_and_predicts(out, ACTWeightedPolicy, data["root"])
    assert policy.config.sample_weights_path == str(data["sidecar"])


# -------------------------------------------------- the weights lerobot's update_policy applies


def rabc_by_hand(progress: Path, chunk: int, kappa=0.01, eps=1e-6) -> dict[int, float]:
    """RA-BC's raw weight of every frame (the RA-BC paper's Eq. 8-9 as lerobot 0.4.4 documents
    them): r = p[min(t + chunk, last)] - p[t] within the episode; mu = max(mean r, 0), sigma =
    max(std r, eps); w = 1 for r > kappa, clip((r - (mu - 2 sigma)) / (4 sigma + eps), 0, 1)
    for 0 <= r <= kappa, 0 for r < 0."""
    t = pq.read_table(progress).to_pydict()
    index, ep, p = (np.asarray(t[c]) for c in ("index", "episode_index", "progress_sparse"))
    r = np.empty(len(index))
    for e in np.unique(ep):
        sel = np.flatnonzero(ep == e)
        ahead = np.minimum(np.arange(len(sel)) + chunk, len(sel) - 1)
        r[sel] = p[sel][ahead] - p[sel]
    mu, sigma = max(r.mean(), 0.0), max(r.std(), eps)
    soft = np.clip((r - (mu - 2 * sigma)) / (4 * sigma + eps), 0, 1)
    w = np.where(r > kappa, 1.0, np.where(r >= 0, soft, 0.0))
    return dict(zip(index.tolist(), w.tolist(), strict=True))


def tiny_policy(root: Path, **extra):
    """A tiny act_weighted policy on the dataset (no dropout, no VAE: a loss without noise),
    lerobot's preprocessor for it, and one preprocessed batch of 8 frames of every episode."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from features.lerobot_policy.configuration_act_weighted import ACTWeightedConfig

    meta = LeRobotDatasetMetadata("local/ds", root=root)
    cfg = ACTWeightedConfig(
        device="cpu", pretrained_backbone_weights=None, chunk_size=CHUNK, n_action_steps=CHUNK,
        dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
        use_vae=False, dropout=0.0, **extra,
    )  # fmt: skip
    torch.manual_seed(0)
    ds = LeRobotDataset("local/ds", root=root, delta_timestamps=None)
    policy = make_policy(cfg, ds_meta=meta)
    ds = LeRobotDataset("local/ds", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    picks = [0, 7, 20, 26, 35, 50, 60, 90]  # all four episodes: the dip, takeovers, the loss
    items = [ds[i] for i in picks]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}  # fmt: skip
    batch["task"] = [it["task"] for it in items]
    return policy, pre(batch)


def update(policy, batch, **kw) -> float:
    """One step of lerobot's own `update_policy`; the loss it computed."""
    import torch
    from accelerate import Accelerator
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    names = ("loss", "grad_norm", "lr", "update_s", "dataloading_s")  # as lerobot_train's
    tracker = MetricsTracker(4, 100, 1, {n: AverageMeter(n, ":.3f") for n in names})
    opt = torch.optim.SGD(policy.parameters(), lr=0.0)
    tracker, _ = update_policy(tracker, policy, batch, opt, 10.0, Accelerator(cpu=True), **kw)
    return tracker.metrics["loss"].val


def test_update_policy_applies_rabc_weights_from_the_progress_file(data):
    import torch
    from lerobot.utils.rabc import RABCWeights

    policy, batch = tiny_policy(data["root"])
    rabc = RABCWeights(data["progress"], chunk_size=CHUNK, device=torch.device("cpu"))
    by_hand = rabc_by_hand(data["progress"], CHUNK)
    w = torch.tensor([by_hand[int(i)] for i in batch["index"]])
    assert (w == 0).any() and (w == 1).any(), w  # the dip in episode 1 is weighted 0
    w = w * len(w) / (w.sum() + 1e-6)  # normalised per batch, as RABCWeights does
    with torch.no_grad():
        per_sample, _ = policy.forward(batch, reduction="none")
        assert torch.allclose(per_sample.mean(), policy.forward(batch)[0])  # ACT's own loss
    expected = float((per_sample * w).sum() / (w.sum() + 1e-6))
    got = update(policy, batch, rabc_weights_provider=rabc)
    assert got == pytest.approx(expected, rel=1e-5)
    assert got != pytest.approx(float(per_sample.mean()), rel=1e-3)  # the weights did something


def test_update_policy_applies_the_sidecar_weights(data):
    import torch

    policy, batch = tiny_policy(data["root"], sample_weights_path=str(data["sidecar"]))
    side = pq.read_table(data["sidecar"]).to_pydict()
    w_of = dict(zip(side["index"], side["weight"], strict=True))
    w = torch.tensor([w_of[int(i)] for i in batch["index"]])
    assert set(w.tolist()) == {0.0, 1.0, 9.0}  # vf-mask's zero, autonomous 1, takeover 9
    with torch.no_grad():
        per_sample, _ = policy.per_sample_loss(batch)  # ACT's loss, before any weight
    expected = float((per_sample * w).mean() / np.mean(side["weight"]))
    assert update(policy, batch) == pytest.approx(expected, rel=1e-5)
    # both weightings at once are refused, not multiplied
    with pytest.raises(ValueError, match="would both weight the loss"):
        policy.forward(batch, reduction="none")


def test_weighted_sampler_draws_frames_by_their_sidecar_weight(data):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from features.lerobot_weights import SidecarError, SidecarWeights

    side = SidecarWeights(data["sidecar"])
    ds = LeRobotDataset("local/ds", root=data["root"])
    n = 40_000
    drawn = torch.tensor(list(side.sampler(ds, n, torch.Generator().manual_seed(0))))
    w = side.of(np.asarray(ds.hf_dataset["index"])).numpy()
    counts = np.bincount(drawn.numpy(), minlength=len(w))
    assert counts[w == 0].sum() == 0  # masked frames are never drawn
    p = w / w.sum()
    for cls in np.unique(w[w > 0]):  # each weight class's share within 4 standard errors
        share = p[w == cls].sum()
        assert abs(counts[w == cls].sum() / n - share) < 4 * np.sqrt(share * (1 - share) / n)
    with pytest.raises(SidecarError, match="frame index 999 is not in the sidecar"):
        side.of(torch.tensor([3, 999]))


# ------------------------------------------------------------------------ what cannot drift


def test_rabc_policies_named_are_those_whose_forward_takes_reduction():
    """`vf progress` and docs/weights.md name the pinned lerobot's RA-BC policies: exactly the
    importable policies whose forward takes `reduction`; ACT's and Diffusion's do not (which is
    why the plugin exists), the plugin's does."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import features.lerobot_policy  # noqa: F401
    from vfjax.cli.weights import RABC_POLICIES, rabc_hint

    takes = set()
    for name in sorted(PreTrainedConfig.get_known_choices()):
        try:
            cls = get_policy_class(name)
        except (ImportError, ValueError):  # an extra this install lacks (wall_x: peft)
            continue
        if "reduction" in inspect.signature(cls.forward).parameters:
            takes.add(name)
    assert takes == {*RABC_POLICIES, "act_weighted"}, takes
    assert {"act", "diffusion"}.isdisjoint(takes)
    text = DOC.read_text()
    said = re.search(r"RA-BC-capable policies in lerobot 0\.4\.4: (.*?)\.", text, flags=re.S)
    assert said and set(re.findall(r"`(\w+)`", said.group(1))) == set(RABC_POLICIES), said
    hint = "\n".join(rabc_hint("F.parquet"))
    assert ", ".join(RABC_POLICIES) in hint
    # both flag forms, as docs/weights.md shows them
    assert "--use_rabc=true --rabc_progress_path=F.parquet" in hint
    assert "--sample_weighting.type=rabc --sample_weighting.progress_path=F.parquet" in hint
    assert "--sample_weighting.type=rabc --sample_weighting.progress_path=" in text
