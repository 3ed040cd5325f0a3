"""A disk that fills up while `vf` writes: one line that names the output and says how to go on
(exit 2), what was written before kept, and the same command finishing once there is space.

The disk is a real filesystem of a few MiB (a tmpfs mounted for the test; it needs root, or the
capability to mount, which the CI machine and this one have), the commands the `vf` console
script in its own process, as a user runs them:

- `vf train` whose third checkpoint does not fit: refused naming the run and `--resume`; the two
  complete checkpoints are kept, and `--resume` on a larger disk finishes the run from them.
- `vf export --force` over an existing export, on a disk with room for one export only: refused
  by name, the existing export byte for byte as it was; with room, the same command replaces it.
- `vf weights --force` over an existing sidecar that leaves no room for the new one: refused by
  name, the old sidecar and summary byte for byte as they were; with room, replaced.
- `vf sweep` (the long form) whose third checkpoint does not fit: as `vf train`.
- `vf extract` whose store does not fit: refused by name; rerun on a larger disk, the same
  command writes a store equal to one extracted without the fault.
- `vf progress --force` over an existing progress file: as `vf weights`.
- `vf sim` (the long form) whose dataset does not fit: refused by name, nothing of it left on
  the disk; rerun with room, the same dataset as one simulated without the fault.
"""

import contextlib
import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from toy import toy_annotations, toy_corpus, toy_store

VF = str(Path(sys.executable).with_name("vf"))


@contextlib.contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of `size` mounted at `path` (remount it larger with `grow`)."""
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                         capture_output=True, text=True)  # fmt: skip
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def grow(path: Path, size: str) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(path)], check=True)


def vf(*args) -> subprocess.CompletedProcess:
    return subprocess.run([VF, *map(str, args)], capture_output=True, text=True, timeout=600)


def refused_by_name(res, out: Path, *fragments: str) -> None:
    """Exit 2 and one line `error: ...` on stderr naming `out` (Orbax's background threads may
    print tracebacks around it while training's process ends: docs/reliability.md)."""
    assert res.returncode == 2, res.stdout + res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {out}: no space left on its disk while `vf "), lines[0]
    for text in fragments:
        assert text in lines[0], lines[0]


def digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    base = tmp_path_factory.mktemp("disk-full")
    corpus, anns = toy_corpus()
    toy_store(base / "store", corpus)
    return base, base / "store", toy_annotations(base / "annotations", corpus, anns)


def test_training_on_a_full_disk_resumes_from_its_last_checkpoint(toy, tmp_path):
    _, store, ann = toy
    train = ("train", store, "--config", "tiny", "--annotations", ann,
             "--set", "train.max_epochs=4", "--set", "train.patience=8")  # fmt: skip
    # A checkpoint of the tiny model is about 2.8 MiB: two fit in 7 MiB, the third does not.
    with small_disk(tmp_path / "disk", "7m") as disk:
        out = disk / "run"
        res = vf(*train, "--out", out)
        refused_by_name(res, out, "vf train", "--resume", "the last complete checkpoint")
        steps = sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())
        assert steps and steps[-1] < 4, steps  # the complete ones, kept
        grow(disk, "64m")
        res = vf(*train, "--out", out, "--resume")
        assert res.returncode == 0, res.stdout + res.stderr
        history = (out / "history.csv").read_text().splitlines()
        assert [int(r.split(",")[0]) for r in history[1:]] == [1, 2, 3, 4]


def test_an_export_that_does_not_fit_leaves_the_existing_one_as_it_was(toy, tmp_path):
    base, store, ann = toy
    run = base / "run-for-export"
    res = vf("train", store, "--out", run, "--config", "tiny", "--annotations", ann,
             "--set", "train.max_epochs=2")  # fmt: skip
    assert res.returncode == 0, res.stderr
    first = tmp_path / "critic"
    assert vf("export", run, "--out", first).returncode == 0
    size = sum(p.stat().st_size for p in first.rglob("*") if p.is_file())
    # room for the existing export and a little more, not for a second one beside it
    with small_disk(tmp_path / "disk", f"{size + size // 4 + 64 * 1024}") as disk:
        out = disk / "critic"
        shutil.copytree(first, out)
        before = digests(out)
        res = vf("export", run, "--out", out, "--force")
        refused_by_name(res, out, "vf export", "written whole or not at all")
        assert "Traceback" not in res.stderr
        assert digests(out) == before  # the export that was there, byte for byte
        grow(disk, "64m")
        res = vf("export", run, "--out", out, "--force")
        assert res.returncode == 0, res.stderr
        assert digests(out).keys() == before.keys()


def test_an_extraction_that_fills_its_disk_finishes_when_rerun(tmp_path):
    pytest.importorskip("lerobot")
    import numpy as np
    import tiny_lerobot as tiny

    from vfjax.formats.store import open_store

    root = tiny.write_v30(tmp_path / "ds", lengths=(20, 30), cameras=("cam_high",), size=(32, 32))
    views = tmp_path / "views.toml"
    views.write_text('[[views]]\nname = "top"\ncamera = "observation.images.cam_high"\n')
    extract = ("extract", f"{root}=rollout", "--random-init", "--encoder-size", "vit-s16",
               "--resolution", "32", "--views", views)  # fmt: skip
    assert vf(*extract, "--out", tmp_path / "reference").returncode == 0
    # the whole store is about 200 KiB in 4 KiB blocks: 120 KiB holds part of it
    with small_disk(tmp_path / "disk", "120k") as disk:
        out = disk / "store"
        res = vf(*extract, "--out", out)
        refused_by_name(res, out, "vf extract", "rerun the same command")
        assert "Traceback" not in res.stderr
        grow(disk, "8m")
        res = vf(*extract, "--out", out)
        assert res.returncode == 0, res.stderr
        got, want = open_store(out).load(), open_store(tmp_path / "reference").load()
        assert got.keys() == want.keys()
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_a_sidecar_that_does_not_fit_leaves_the_existing_one_as_it_was(tmp_path):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny
    from toy import write_predictions

    lengths = (20, 30, 40)
    root = tiny.write_v30(tmp_path / "ds", lengths=lengths, cameras=("cam_high",), size=(16, 16))
    run = tmp_path / "run"
    write_predictions(run / "eval" / "predictions.parquet", lengths, tiny.takeover)
    first = tmp_path / "first"
    weights = ("weights", run, "--dataset", root, "--scheme")
    assert vf(*weights, "awr", "--out", first / "w.parquet").returncode == 0
    size = sum(p.stat().st_size for p in first.iterdir())
    with small_disk(tmp_path / "disk", f"{size + 8 * 1024}") as disk:
        for p in first.iterdir():
            shutil.copy(p, disk / p.name)
        before = digests(disk)
        res = vf(*weights, "vf-mask", "--out", disk / "w.parquet", "--force")
        refused_by_name(res, disk / "w.parquet", "vf weights", "written whole or not at all")
        assert "Traceback" not in res.stderr
        assert digests(disk) == before  # the awr sidecar and its summary, as they were
        grow(disk, "4m")
        res = vf(*weights, "vf-mask", "--out", disk / "w.parquet", "--force")
        assert res.returncode == 0, res.stderr
        assert digests(disk) != before


def test_a_progress_file_that_does_not_fit_leaves_the_existing_one_as_it_was(tmp_path):
    pytest.importorskip("lerobot")
    import pyarrow.parquet as pq
    import tiny_lerobot as tiny
    from toy import write_predictions

    lengths = (20, 30, 40)
    root = tiny.write_v30(tmp_path / "ds", lengths=lengths, cameras=("cam_high",), size=(16, 16))
    run = tmp_path / "run"
    write_predictions(run / "eval" / "predictions.parquet", lengths, tiny.takeover)
    first = tmp_path / "first" / "progress.parquet"
    progress = ("progress", run, "--dataset", root)
    assert vf(*progress, "--out", first).returncode == 0
    size = sum(p.stat().st_size for p in first.parent.iterdir())
    # room for the existing file and a little more, not for a second one beside it
    with small_disk(tmp_path / "disk", f"{size + 8 * 1024}") as disk:
        out = disk / "progress.parquet"
        shutil.copy(first, out)
        before = digests(disk)
        res = vf(*progress, "--out", out, "--force")
        refused_by_name(res, out, "vf progress", "written whole or not at all")
        assert "Traceback" not in res.stderr
        assert digests(disk) == before  # the file that was there, byte for byte
        grow(disk, "4m")
        res = vf(*progress, "--out", out, "--force")
        assert res.returncode == 0, res.stderr
        assert pq.read_table(out).num_rows == sum(lengths)  # every frame has its progress


@pytest.mark.long  # two simulations: `make test-long`
def test_a_simulation_that_fills_its_disk_leaves_nothing_and_finishes_when_rerun(tmp_path):
    pytest.importorskip("mujoco")
    sim = ("sim", "--task", "transfer-cube", "--episodes", "2", "--height", "32", "--width",
           "40", "--fps", "2", "--workers", "1")  # fmt: skip
    reference = tmp_path / "reference"
    assert vf(*sim, "--out", reference).returncode == 0
    size = sum(p.stat().st_size for p in reference.rglob("*") if p.is_file())
    with small_disk(tmp_path / "disk", f"{size // 2}") as disk:
        out = disk / "ds"
        res = vf(*sim, "--out", out)
        refused_by_name(res, out, "vf sim", "written whole or not at all")
        assert "Traceback" not in res.stderr
        assert sorted(p.name for p in disk.iterdir()) == []  # no partial dataset left behind
        grow(disk, "64m")
        res = vf(*sim, "--out", out)
        assert res.returncode == 0, res.stderr
        got, want = digests(out), digests(reference)
        assert got.keys() == want.keys()
        same = [k for k in want if k.startswith("data/") or k.endswith(".csv")]
        assert same and all(got[k] == want[k] for k in same)  # frames and ground truth


@pytest.mark.long  # the training path again, five members a checkpoint: `make test-long`
def test_a_sweep_on_a_full_disk_resumes_from_its_last_checkpoint(toy, tmp_path):
    _, store, ann = toy
    sweep = ("sweep", store, "--sweep", "label-ablation", "--config", "tiny", "--annotations",
             ann, "--set", "train.max_epochs=4", "--set", "train.patience=8")  # fmt: skip
    # five members a checkpoint, about 14 MiB: two fit in 35 MiB, the third does not
    with small_disk(tmp_path / "disk", "35m") as disk:
        out = disk / "sweep"
        res = vf(*sweep, "--out", out)
        refused_by_name(res, out, "vf sweep", "--resume")
        grow(disk, "256m")
        res = vf(*sweep, "--out", out, "--resume")
        assert res.returncode == 0, res.stdout + res.stderr
        (run,) = [p.parent for p in out.rglob("history.csv")]
        epochs = {int(r.split(",")[0]) for r in (run / "history.csv").read_text().splitlines()[1:]}
        assert epochs == {1, 2, 3, 4}
        assert len((out / "results.csv").read_text().splitlines()) == 1 + 5  # the five shapes
