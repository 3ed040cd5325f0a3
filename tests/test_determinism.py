"""Same seed, same result: a run repeated in a fresh process is bit for bit the same; the mapped and vmapped member forms agree to float reassociation; bf16 matmuls stay within
a stated tolerance of float32 (docs/reliability.md, "Same seed, same result").

Tolerances, measured on the tiny model, two seeds, three epochs of 16 episodes of the toy
corpus: a repeated run 0 (exactly equal, in the same process or another), map against vmap
3e-7 relative (the order of additions differs), bf16 against float32 4e-3 relative; at the
tests' two epochs of 8 episodes: 0, 8e-8 and 8e-4. The tests hold them to 0, 1e-5 and 2e-2.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from toy import toy_corpus

from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.run import fit
from vfjax.sweep import member_hparams
from vfjax.train import stack_members

ROOT = Path(__file__).resolve().parents[1]
# Two epochs (the second starts from the first's state, so a difference carried over from an
# epoch shows) of eight episodes: the same code paths as a longer run, at a third of its cost.
EPOCHS = 2
N_EPISODES = 8
BASE = [f"train.max_epochs={EPOCHS}", f"train.patience={EPOCHS}", "train.lr=0.001"]
SEEDS = (0, 1)

FRESH = """
import json, sys
sys.path.insert(0, {tests!r})
from test_determinism import curves
print(json.dumps(curves({sets!r}, {out!r})))
"""


def curves(sets: list[str], out: str) -> list[list[float]]:
    """(val_mse, loss) of every history row of a two-seed run of the tiny model."""
    corpus, anns = toy_corpus(n_episodes=N_EPISODES)
    cfg = override(get_config("tiny"), BASE + sets)
    data, split = build_train_data(corpus, anns, cfg, 4)
    members = stack_members([member_hparams(cfg, {"seed": s}) for s in SEEDS])
    res = fit(cfg, data, split, members, out, log=lambda s: None)
    return [[h["val_mse"], h["loss"]] for h in res.history]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("det")
    forms = {
        "vmap": ["train.members=vmap"],
        "map": ["train.members=map"],
        "bf16": ["train.members=vmap", "model.matmul=bfloat16"],
    }
    return {name: np.array(curves(sets, str(tmp / name))) for name, sets in forms.items()}


@pytest.mark.slow
def test_the_same_seed_gives_the_same_run_in_a_fresh_process(runs, tmp_path):
    code = FRESH.format(
        tests=str(ROOT / "tests"), sets=["train.members=vmap"], out=str(tmp_path / "fresh")
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    fresh = np.array(json.loads(proc.stdout.strip().splitlines()[-1]))
    np.testing.assert_array_equal(fresh, runs["vmap"])  # bit for bit


@pytest.mark.slow
def test_mapped_and_vmapped_members_agree(runs):
    assert runs["map"].shape == runs["vmap"].shape == (EPOCHS * len(SEEDS), 2)
    np.testing.assert_allclose(runs["map"], runs["vmap"], rtol=1e-5)


@pytest.mark.slow
def test_bf16_matmuls_stay_within_two_percent_of_float32(runs):
    np.testing.assert_allclose(runs["bf16"], runs["vmap"], rtol=2e-2)
    assert not np.array_equal(runs["bf16"], runs["vmap"])  # bf16 really ran
