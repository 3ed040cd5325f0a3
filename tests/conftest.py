"""Shared test fixtures: where `../shared/` lives, and the real console script."""

import os
import shutil
import sys
from pathlib import Path

import pytest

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
