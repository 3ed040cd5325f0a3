"""The shared G1 set (`../shared/datasets/g1_pick_bottle_v21`, or under $VFJAX_SHARED) and the one
feature store of it that several test modules read: `g1_store`.

`g1_store` is `vf extract G1 --views VIEWS_TOML` at test size (`toy.FAST`), extracted once per
test run, however many modules and worker processes ask for it: under pytest-xdist each worker
is its own process, so the store goes to the run's temporary folder that every worker shares
(the parent of the worker's own, pytest-xdist's documented recipe), the first worker builds it
under a file lock and the others wait for it and read it. It is written under a temporary name
and renamed once complete, so that no reader ever sees half a store. A test reads it and never
writes into it. Its extraction takes minutes on a small CPU: a test that uses it is `slow`.

tests/test_own_robot.py and tests/test_exp_bf16_encoder.py extract the set themselves, to other
stores: the views `vf views init` writes and the source tag `rollout` (the user's path); the
first at the set's first six episodes (all twelve in its long form), the second at its first three.

A module takes it with `from g1 import g1_store_fixture` (pytest finds a fixture imported into a
test module's namespace; the function's own name is not the fixture's, so that a test's
`g1_store` argument does not shadow the import).
"""

import os
import shutil
from pathlib import Path

import pytest
from toy import FAST, VIEWS_TOML, run

G1 = "datasets/g1_pick_bottle_v21"


def extract_g1_store(shared_dir: Path, out: Path) -> Path:
    """`vf extract` of the shared G1 set into `out` (VIEWS_TOML, FAST, the default source tag):
    written to `out.partial` and renamed to `out` once the command finished."""
    views = out.with_name(out.name + "-views.toml")
    views.write_text(VIEWS_TOML)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():  # a build of an earlier, interrupted attempt
        shutil.rmtree(partial)
    res = run("extract", shared_dir / G1, "--views", views, *FAST, "--out", partial)
    assert res.exit_code == 0, res.output
    os.rename(partial, out)
    return out


@pytest.fixture(scope="session", name="g1_store")
def g1_store_fixture(shared_dir, tmp_path_factory) -> Path:
    """The shared G1 set's test-size feature store, extracted once per run (see the module)."""
    pytest.importorskip("torch")
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # one process: the session is the run
        return extract_g1_store(shared_dir, tmp_path_factory.mktemp("g1") / "store")
    from filelock import FileLock

    out = tmp_path_factory.getbasetemp().parent / "g1-store"  # shared by the run's workers
    with FileLock(str(out) + ".lock"):
        if not out.is_dir():
            extract_g1_store(shared_dir, out)
    return out
