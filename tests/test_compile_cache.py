"""JAX's persistent compilation cache under the real `vf train`: the console script reads
`JAX_COMPILATION_CACHE_DIR` from its environment (nothing in vfjax sets it), and a second
identical run compiles nothing (every program it hands to XLA is loaded from the cache) and
trains to the same result, bit for bit (docs/training.md)."""

import os
import re
import subprocess

import pytest
from toy import toy_annotations, toy_corpus, toy_store

from experiments import kill_anywhere as K

# JAX_LOG_COMPILES's lines: "jit(f)" when compiled, its module "jit_f" when loaded
COMPILED = re.compile(r"Finished XLA compilation of jit\((\S+)\) in")
HIT = re.compile(r"Persistent compilation cache hit for 'jit_([^']+)'")


def _entries(cache):
    """The cache's entries, each with its size and modification time."""
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in cache.iterdir()}


# The short form trains one epoch on eight episodes (every program of a run is compiled in its
# first epoch: training, validation, keeping the best); the long form two on twelve.
SIZES = [
    pytest.param(1, 8, id="short"),
    pytest.param(2, 12, id="full", marks=pytest.mark.long),
]


@pytest.mark.slow
@pytest.mark.parametrize("epochs, n_episodes", SIZES)
def test_a_second_identical_vf_train_loads_every_program_from_the_cache(
    vf_exe, tmp_path, epochs, n_episodes
):
    corpus, anns = toy_corpus(n_episodes=n_episodes)
    toy_store(tmp_path / "store", corpus)
    toy_annotations(tmp_path / "annotations", corpus, anns)
    cache = tmp_path / "jax-cache"
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        # every program, however quick to compile or small (as tests/conftest.py sets)
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
        # JAX's default, no size limit: without eviction a hit writes nothing (the suite's own
        # cache sets a limit for its lock, and each hit then rewrites an access-time file)
        "JAX_COMPILATION_CACHE_MAX_SIZE": "-1",
        # one line per program handed to XLA, and one per load from the persistent cache
        "JAX_LOG_COMPILES": "1",
    }

    def train(out):
        cmd = [
            vf_exe, "train", tmp_path / "store", "--out", out, "--annotations",
            tmp_path / "annotations", "--config", "tiny", "--set", f"train.max_epochs={epochs}",
            # tiny's one warm-up epoch must be shorter than the run: none in a run of one epoch
            "--set", f"train.warmup_epochs={min(1, epochs - 1)}",
            "--set", "data.task=sandwich", "--no-tensorboard",
        ]  # fmt: skip
        res = subprocess.run(
            [str(c) for c in cmd], env=env, capture_output=True, text=True, timeout=600
        )
        assert res.returncode == 0, res.stderr[-3000:]
        return COMPILED.findall(res.stderr), HIT.findall(res.stderr)

    compiled, hits = train(tmp_path / "first")
    # the training epoch (`lax.map`ped over the members on one CPU, else vmapped) among them
    assert {"mapped", "epoch"} & set(compiled) and "keep_best" in compiled, compiled
    assert not hits  # a fresh cache
    first = _entries(cache)
    assert len(first) >= len(set(compiled)) > 0  # each program written (JAX read the variable)

    compiled_again, hits = train(tmp_path / "second")
    assert sorted(compiled_again) == sorted(compiled)  # the same programs, in the same number
    assert sorted(hits) == sorted(compiled_again), "compiled, not loaded: " + ", ".join(
        sorted(set(compiled_again) - set(hits))
    )
    assert _entries(cache) == first  # nothing new written, nothing rewritten
    # Loaded executables train exactly as compiled ones: history, checkpoint and parameters.
    assert K.compare_run(tmp_path / "first", tmp_path / "second") == []


def test_an_entry_left_without_its_access_time_is_removed_so_the_cache_takes_new_ones(tmp_path):
    """JAX's size-limited cache (the suite's) fails every write once one entry lacks its
    `-atime` file (a process killed between the entry's two writes); the suite deletes such
    entries before it starts (tests/conftest.py)."""
    from conftest import mend_jax_cache
    from jax._src.lru_cache import LRUCache

    cache = LRUCache(str(tmp_path), max_size=1 << 20)
    cache.put("killed", b"half an executable")
    (tmp_path / "killed-atime").unlink()  # what a kill between the two writes leaves
    with pytest.raises(FileNotFoundError):
        cache.put("next", b"another program")
    assert mend_jax_cache(tmp_path) == 1
    cache.put("next", b"another program")
    assert cache.get("next") == b"another program" and cache.get("killed") is None
    assert mend_jax_cache(tmp_path) == 0
