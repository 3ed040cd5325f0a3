"""A checkpoint damaged on disk (a flipped byte, a truncated file) is told from an intact one:
evaluation and export refuse it by name, and `--resume` sets it aside and goes back to the
newest intact checkpoint, reaching the result of the run that was never damaged."""

import json

import jax
import numpy as np
import pytest
from toy import toy_corpus

from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.formats.errors import VfError
from vfjax.run import fit, load_best_params
from vfjax.rundir import DAMAGED_DIR, DIGESTS_FILE, checkpoint_damage, checkpoint_steps
from vfjax.train import HParams, stack_members

CFG = override(get_config("tiny"), ["train.max_epochs=3", "train.patience=8", "train.lr=0.001"])


@pytest.fixture(scope="module")
def toy():
    corpus, anns = toy_corpus()  # the shapes tests/test_train.py compiles: the cache has them
    return build_train_data(corpus, anns, CFG, n_stages=4)


def members():
    return stack_members([HParams.from_config(CFG, seed=1)])


def biggest_file(step_dir):
    return max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_a_flipped_byte_is_refused_by_name_and_resume_goes_back_to_the_intact_checkpoint(
    toy, tmp_path
):
    data, split = toy
    run = tmp_path / "run"
    full = fit(CFG, data, split, members(), run, log=lambda s: None)
    want = jax.tree.leaves(load_best_params(run, CFG))
    assert checkpoint_steps(run) == [3, 2]  # Orbax keeps two
    digests = json.loads((run / DIGESTS_FILE).read_text())
    assert set(digests) == {"2", "3"} and all(digests.values())
    assert checkpoint_damage(run, 3) is None and checkpoint_damage(run, 2) is None

    victim = biggest_file(run / "checkpoints" / "3")
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    victim.write_bytes(bytes(raw))
    damage = checkpoint_damage(run, 3)
    assert str(victim) in damage and "sha256 differs" in damage
    # What vf eval and vf export read: refused, naming the file and what to do
    with pytest.raises(VfError, match="latest checkpoint \\(epoch 3\\) is damaged") as refused:
        load_best_params(run, CFG)
    assert str(victim) in str(refused.value) and "--resume" in str(refused.value)

    lines = []
    resumed = fit(CFG, data, split, members(), run, resume=True, log=lines.append)
    said = [line for line in lines if "damaged" in line]
    assert len(said) == 1 and str(victim) in said[0] and "resumes from the one before" in said[0]
    assert any("resuming" in line and "after epoch 2" in line for line in lines)
    # Epoch 3 trained again from epoch 2's state: the run that was never damaged, bit for bit
    assert resumed.epochs_run == 3
    assert [h["val_mse"] for h in resumed.history] == [h["val_mse"] for h in full.history]
    for x, y in zip(want, jax.tree.leaves(load_best_params(run, CFG)), strict=True):
        np.testing.assert_array_equal(x, y)
    # Nothing written is lost: the damaged checkpoint is kept beside the run, byte for byte
    (aside,) = (run / DAMAGED_DIR).iterdir()
    assert aside.name.startswith("3-")
    assert (aside / victim.relative_to(run / "checkpoints" / "3")).read_bytes() == bytes(raw)
    assert checkpoint_damage(run, 3) is None  # the new epoch 3, with its own digests


def test_a_truncated_file_is_damage_and_a_run_with_every_checkpoint_damaged_says_so(toy, tmp_path):
    data, split = toy
    run = tmp_path / "run"
    fit(CFG, data, split, members(), run, log=lambda s: None)
    for step in (3, 2):
        victim = biggest_file(run / "checkpoints" / str(step))
        with open(victim, "r+b") as f:
            f.truncate(victim.stat().st_size // 2)
        assert str(victim) in checkpoint_damage(run, step)
    lines = []
    with pytest.raises(VfError, match=r"no intact checkpoint to resume from.*--force"):
        fit(CFG, data, split, members(), run, resume=True, log=lines.append)
    assert sum("damaged" in line for line in lines) == 2
    assert sorted(p.name.split("-")[0] for p in (run / DAMAGED_DIR).iterdir()) == ["2", "3"]


def test_a_missing_file_is_damage_and_a_checkpoint_without_digests_is_trusted(toy, tmp_path):
    data, split = toy
    run = tmp_path / "run"
    fit(CFG, data, split, members(), run, log=lambda s: None)
    victim = biggest_file(run / "checkpoints" / "3")
    victim.unlink()
    assert checkpoint_damage(run, 3) == f"{victim} is missing"
    # A run from a version before the digests (or killed before it wrote them): nothing to
    # check against, so its checkpoints are read as before
    (run / DIGESTS_FILE).unlink()
    assert checkpoint_damage(run, 3) is None and checkpoint_damage(run, 2) is None
