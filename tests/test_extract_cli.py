"""`vf extract` and `vf views` as a user runs them, including a real kill and resume.

The kill: `vf extract` of a tiny dataset as its own process, SIGKILLed once the store has its
first episode; the same command run again (in this process) finishes it, and the store is the
uninterrupted run's bit for bit. The same process, before the kill, shows that the PyTorch side
loads no jax. The long form kills the extraction of the whole shared G1 set (AV1) and resumes it
as a second process, against tests/g1.py's `g1_store`.
"""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402
from g1 import G1, g1_store_fixture  # noqa: E402, F401  (the g1_store fixture)
from toy import FAST, VIEWS_TOML, run  # noqa: E402

from features.views import ALOHA_VIEWS, load_views  # noqa: E402
from vfjax.formats.store import EPISODE_MARKERS, IncompleteStoreError, open_store  # noqa: E402


@pytest.fixture
def views_file(tmp_path):
    path = tmp_path / "views.toml"
    path.write_text(VIEWS_TOML)
    return path


def test_extract_refuses_to_run_without_weights(shared_dir, tmp_path, views_file):
    res = run("extract", shared_dir / G1, "--out", tmp_path / "s", "--views", views_file)
    assert res.exit_code == 2 and "error: no encoder weights: pass --encoder-weights" in res.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--resolution", "518"], "resolution 518 px is not a multiple of DINOv3's 16-px patch"),
        (["--encoder-size", "vit-h16"], "--encoder-size must be one of vit-s16, vit-b16, vit-l16"),
        (
            ["--encoder-weights", "/no/such.pth"],
            "--encoder-weights and --random-init are exclusive",
        ),
    ],
)
def test_extract_bad_settings(shared_dir, tmp_path, views_file, args, message):
    res = run(
        "extract", shared_dir / G1, "--out", tmp_path / "s", "--views", views_file, *FAST, *args
    )
    assert res.exit_code == 2 and message in res.stderr


def test_extract_names_the_dataset_and_camera(shared_dir, tmp_path):
    res = run(
        "extract", shared_dir / G1, "--out", tmp_path / "s", *FAST
    )  # default: the ALOHA views
    assert res.exit_code == 2
    assert (
        f"error: dataset {(shared_dir / G1).resolve()}, camera observation.images.cam_left_wrist: "
        "the views use" in res.stderr
    )
    res = run("extract", tmp_path / "nowhere=rollout", "--out", tmp_path / "s", *FAST)
    assert res.exit_code == 2 and "nowhere: no such directory" in res.stderr
    res = run("extract", f"{tmp_path}=robot", "--out", tmp_path / "s", *FAST)
    assert (
        res.exit_code == 2 and "source tag 'robot' is not one of expert, rollout, hil" in res.stderr
    )


def test_views_show_prints_a_file_that_reads_back(tmp_path):
    res = run("views", "show")
    assert res.exit_code == 0
    path = tmp_path / "aloha.toml"
    path.write_text(res.stdout)
    assert load_views(path).views == ALOHA_VIEWS.views


def test_views_draw_renders_the_boxes(shared_dir, tmp_path, views_file):
    from PIL import Image

    out = tmp_path / "views.png"
    res = run(
        "views",
        "draw",
        shared_dir / G1,
        "--out",
        out,
        "--views",
        views_file,
        "--episode",
        "3",
        "--time-s",
        "2",
    )
    assert res.exit_code == 0, res.output
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape == (480, 640, 3)
    # The ROI's outline (the second view's colour) runs along its left edge at x = 0.3 * 640.
    assert np.all(image[150:350, 193] == (60, 180, 75))
    assert (
        run("views", "draw", shared_dir / G1, "--out", out).exit_code == 2
    )  # exists: needs --force
    res = run("views", "draw", shared_dir / G1, "--out", out, "--force")
    assert res.exit_code == 2 and "camera observation.images.cam_left_wrist" in res.stderr


def test_rerun_of_a_complete_store(tmp_path, views_file):
    dataset = tiny.write_v2(tmp_path / "ds", lengths=(20, 35))
    store = tmp_path / "s"
    args = [
        "extract",
        f"{dataset}=rollout",
        "--out",
        store,
        "--views",
        views_file,
        *FAST,
        "--stride-s",
        "1",
    ]
    first = run(*args)
    assert first.exit_code == 0, first.output
    assert (
        "RANDOM-INITIALISED" in first.stdout
        and "rollout" in first.stdout
        and "2 episodes" in first.stdout
    )
    again = run(*args)
    assert (
        again.exit_code == 0
        and "already complete" in again.stdout
        and "RANDOM-INITIALISED" in again.stdout
    )
    other = run(*args[:-1], "0.5")
    assert (
        other.exit_code == 2
        and "complete feature store made with other settings (stride_s)" in other.stderr
    )
    assert run(*args[:-1], "0.5", "--force").exit_code == 0
    assert open_store(store).stride_s == 0.5 and open_store(store).n_rows == 4 + 7


def _markers(store):
    folder = store / EPISODE_MARKERS
    return len(list(folder.glob("*.json"))) if folder.is_dir() else 0


def _same_store(a, b):
    x, y = open_store(a), open_store(b)
    strip = lambda meta: {k: v for k, v in meta.items() if k != "created"}  # noqa: E731
    assert json.dumps(strip(x.meta), sort_keys=True) == json.dumps(strip(y.meta), sort_keys=True)
    for name, value in y.load().items():
        np.testing.assert_array_equal(x.read(name), value, err_msg=name)


# The killed extraction's dataset (tests/tiny_lerobot.py, MPEG-4, 10 fps): a short first episode,
# whose journal entry is the signal to kill, and three more (16 samples of 2 views each at the
# default 0.5 s stride) that the process is still encoding when the kill lands.
LENGTHS = (20, 80, 80, 80)


@pytest.fixture(scope="module")
def killed(tmp_path_factory, vf_exe):
    """`vf extract` of a tiny dataset as its own process, SIGKILLed once the store has its first
    episode; beside it the same command run whole, in this process. Before the kill, the
    process's memory map (/proc/PID/maps): the shared libraries it had loaded by then."""
    tmp = tmp_path_factory.mktemp("killed")
    dataset = tiny.write_v2(tmp / "ds", lengths=LENGTHS)
    views = tmp / "views.toml"
    views.write_text(VIEWS_TOML)
    args = [f"{dataset}=rollout", "--views", str(views), *FAST]
    whole = tmp / "whole"
    res = run("extract", *args, "--out", whole)
    assert res.exit_code == 0, res.output

    store = tmp / "killed"
    maps = _kill_after(vf_exe, [*args, "--out", str(store)], store, 1)
    return {"args": args, "store": store, "whole": whole, "done": _markers(store), "maps": maps}


def _kill_after(vf_exe, args, store, episodes: int) -> str:
    """Start `vf extract ARGS`, SIGKILL it once `store` has `episodes` finished episodes; returns
    the process's /proc maps read just before the kill."""
    cmd = [vf_exe, "extract", *args]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while _markers(store) < episodes and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the extraction finished before it could be killed"
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    return maps


@pytest.mark.slow
def test_the_pytorch_side_imports_no_jax(killed):
    """transformers imports jax when it is installed; features/ must stop it (docs/design.md).
    The `vf extract` process, one episode encoded, has loaded no library of jax (jaxlib's, which
    `import jax`, and so flax, optax and orbax, load at once) nor TensorFlow's."""
    libraries = {line.split()[-1] for line in killed["maps"].splitlines() if "/" in line}
    assert any("/torch/" in lib for lib in libraries)  # the map is the extracting process's
    assert not [lib for lib in libraries if "/jaxlib/" in lib or "/tensorflow/" in lib]


@pytest.mark.slow
def test_killed_extraction_resumes_to_the_same_store(killed):
    store, done = killed["store"], killed["done"]
    assert 1 <= done < len(LENGTHS)
    with pytest.raises(IncompleteStoreError):
        open_store(store)
    resumed = run("extract", *killed["args"], "--out", store)  # the same command, again
    assert resumed.exit_code == 0, resumed.output
    assert f"resumed: {done} episodes were finished by an earlier run" in resumed.stdout
    _same_store(store, killed["whole"])  # nothing missing, nothing twice, the same bits


@pytest.mark.slow
@pytest.mark.long
def test_killed_g1_extraction_resumes_to_the_same_store(
    shared_dir, tmp_path, views_file, vf_exe, g1_store
):
    """The short form's kill at the full size: the whole shared G1 set, killed after 3 of its 12
    episodes and resumed as a second process."""
    args = [str(shared_dir / G1), "--views", str(views_file), *FAST]
    whole = g1_store  # the same command, uninterrupted (tests/g1.py)

    killed = tmp_path / "killed"
    cmd = [vf_exe, "extract", *args, "--out", str(killed)]
    _kill_after(vf_exe, cmd[2:], killed, 3)
    done = _markers(killed)
    assert 3 <= done < 12
    with pytest.raises(IncompleteStoreError):
        open_store(killed)

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    resumed = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed: {done} episodes were finished by an earlier run" in resumed.stdout
    _same_store(killed, whole)
