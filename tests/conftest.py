"""Shared test fixtures: where `../shared/` lives, and the real console script.

The whole run (and every process it starts: `vf` commands, the sharded sweep) has
`jax_numpy_rank_promotion="raise"`, so an implicit broadcast of arrays of different ranks in
the JAX code is an error rather than a silent shape bug; the variable is read when jax is
imported, so it is set before any test module imports it.
"""

import os
import shutil
import sys
from pathlib import Path

import pytest

os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
if "jax" in sys.modules:  # imported already (by a plugin): the variable came too late
    sys.modules["jax"].config.update("jax_numpy_rank_promotion", "raise")

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VFJAX_SHARED", ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "datasets").is_dir():
        pytest.skip(f"shared data not found at {SHARED} (set VFJAX_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def vf_exe() -> str:
    """The installed `vf` console script of this environment."""
    exe = Path(sys.executable).parent / "vf"
    if not exe.exists():
        found = shutil.which("vf")
        if not found:
            pytest.fail("the `vf` console script is not installed (run `make setup`)")
        return found
    return str(exe)
