"""Packaging that tells the truth: each layer's imports are declared where that layer is installed,
and the wheel built from the repo installs and runs in a fresh venv (the core alone, or with `jax`).

The fast test walks every module's imports (function-level ones included) and maps each third-party
import to its distribution; the slow tests build the wheel, install it offline from uv's cache into
fresh venvs pinned to uv.lock's versions, and run it from outside the repository.
"""

from __future__ import annotations

import ast
import csv
import importlib.metadata
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vfjax", "features")
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
# The uv that `make` pins (and installs): the lock is read and exported with it alone.
UV_VERSION = re.search(r"^UV_VERSION := (\S+)$", (ROOT / "Makefile").read_text(), re.M)[1]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _req_name(requirement: str) -> str:
    return _norm(re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)[1])


def declared(*extras: str) -> set[str]:
    """The distributions `pip install vfjax[EXTRAS]` declares directly."""
    project = PYPROJECT["project"]
    reqs = list(project["dependencies"])
    for extra in extras:
        reqs += project["optional-dependencies"][extra]
    return {_req_name(r) for r in reqs}


# --------------------------------------------------------------------------------- import walk


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


MODULES = _modules()


def _imports(path: Path, module: str, *, top_level_only: bool) -> set[str]:
    """Dotted names `module` imports: all of them, or only those run when it is imported (not
    those inside function bodies)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()

    def visit(node):
        for child in ast.iter_child_nodes(node):
            if top_level_only and isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            if isinstance(child, ast.Import):
                names.update(a.name for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                names.add(base)
                names.update(f"{base}.{a.name}" for a in child.names)  # submodules imported
            visit(child)

    visit(tree)
    return names


def _closure(seeds, *, top_level_only: bool) -> tuple[set[str], dict[str, set[str]]]:
    """The project modules reached from `seeds` through their imports (an import of a.b.c runs
    a and a.b too), and the third-party top-level names each of them imports."""
    stdlib = sys.stdlib_module_names | {"__future__"}
    seen, todo, third_party = set(), list(seeds), {}
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        for name in _imports(MODULES[module], module, top_level_only=top_level_only):
            top = name.split(".")[0]
            if top in PACKAGES:
                parts = name.split(".")
                todo += [
                    m for i in range(1, len(parts) + 1) if (m := ".".join(parts[:i])) in MODULES
                ]
            elif top not in stdlib:
                third_party.setdefault(top, set()).add(module)
    return seen, third_party


def _layer(prefix: str, *, but: tuple[str, ...] = ()) -> list[str]:
    return [
        m
        for m in MODULES
        if (m == prefix or m.startswith(prefix + "."))
        and not any(m == b or m.startswith(b + ".") for b in but)
    ]


# Each layer, the extras it is installed with, and whether only its import-time imports count.
LAYERS = {
    "formats and the light client": (
        [*_layer("vfjax.formats"), "vfjax.client"], (), False,
    ),
    "the vf shell at start-up (vf --help)": (_layer("vfjax.cli"), (), True),
    "the JAX core": (  # wandb only inside vfjax.curves, for --wandb
        _layer("vfjax", but=("vfjax.formats", "vfjax.client", "vfjax.cli", "vfjax.annotate")),
        ("jax", "wandb"), False,
    ),
    # vf annotate's web application: the formats layer and aiohttp, no jax or torch
    "the annotation app": (_layer("vfjax.annotate"), ("annotate",), False),
    "features (the PyTorch side)": (
        _layer("features", but=("features.sim", "features.extract_ray")), ("torch",), False,
    ),
    # vf extract --ray: the PyTorch side on a Ray cluster
    "features.extract_ray": (_layer("features.extract_ray"), ("torch", "ray"), False),
    "features.sim (the simulator)": (_layer("features.sim"), ("sim",), False),
    "the app (every vf command)": (
        _layer("vfjax.cli"), ("jax", "torch", "sim", "wandb", "annotate", "ray"), False,
    ),
}  # fmt: skip


# Import names a distribution puts on the path through a .pth file, which
# packages_distributions() cannot see: rerun-sdk installs rerun_sdk/rerun and adds rerun_sdk/.
PTH_IMPORTS = {"rerun": ["rerun-sdk"]}


def test_every_layer_imports_only_what_its_install_declares():
    dists = {**importlib.metadata.packages_distributions(), **PTH_IMPORTS}
    problems = []
    for layer, (seeds, extras, top_level_only) in LAYERS.items():
        assert seeds, f"{layer}: no modules"
        have = declared(*extras)
        _, third_party = _closure(seeds, top_level_only=top_level_only)
        for name, users in sorted(third_party.items()):
            found = {_norm(d) for d in dists.get(name, ())}
            where = ", ".join(sorted(users))
            if not found:
                problems.append(f"{layer}: `import {name}` ({where}) is no installed distribution")
            elif not found & have:
                install = f"vfjax[{','.join(extras)}]" if extras else "vfjax"
                problems.append(
                    f"{layer}: `import {name}` ({where}) needs {' or '.join(sorted(found))}, "
                    f"which {install} does not declare"
                )
    assert not problems, "\n".join(problems)


def test_the_walk_sees_function_level_imports_and_the_extras_exist():
    # The walk's own check: a command's heavy imports sit inside its function, and count.
    _, everything = _closure(["vfjax.cli.extract"], top_level_only=False)
    _, at_start = _closure(["vfjax.cli.extract"], top_level_only=True)
    assert "torch" in everything and "torch" not in at_start
    assert set(PYPROJECT["project"]["optional-dependencies"]) == {
        "jax", "torch", "sim", "wandb", "annotate", "ray", "gpu"
    }  # fmt: skip
    assert not declared() & {"jax", "flax", "optax", "orbax-checkpoint", "torch", "lerobot"}


# ------------------------------------------------------------------------------ wheel and venvs


def _uv() -> list[str]:
    for cmd in (["uv"], ["python3", "-m", "uv"]):
        try:
            out = subprocess.run([*cmd, "--version"], capture_output=True, text=True).stdout
        except FileNotFoundError:
            continue
        if out.startswith(f"uv {UV_VERSION}"):
            return cmd
    pytest.fail(f"uv {UV_VERSION} is neither on PATH nor a module of python3 (run `make setup`)")


def _run(cmd, *, cwd, ok=True, **kw) -> subprocess.CompletedProcess:
    # No PYTHONPATH and no active venv: what runs is what the venv holds, nothing of the repo.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    res = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, **kw
    )
    if ok:
        assert res.returncode == 0, f"{cmd}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    _run([*_uv(), "build", "--wheel", "--out-dir", out, ROOT], cwd=ROOT)
    (path,) = out.glob("vfjax-*.whl")
    return path


def _venv(wheel: Path, where: Path, *extras: str) -> Path:
    """A fresh venv with the wheel and its extras, every version uv.lock's, installed offline
    from uv's cache: the lock's packages for those extras first (`uv export`), then the wheel,
    whose own requirements must then all be met by them (offline, nothing else can come)."""
    uv = _uv()
    flags = [a for e in extras for a in ("--extra", e)]
    lock = where / "pylock.deps.toml"
    _run(
        [*uv, "export", "--frozen", "--format", "pylock.toml", "--no-dev", "--no-emit-project",
         *flags, "-o", lock],
        cwd=ROOT,
    )  # fmt: skip
    venv = where / "venv"
    _run([*uv, "venv", "--quiet", "--python", sys.executable, venv], cwd=where)
    python = venv / "bin" / "python"
    _run([*uv, "pip", "install", "--offline", "--python", python, "-r", lock], cwd=where)
    spec = f"{wheel}[{','.join(extras)}]" if extras else str(wheel)
    res = _run([*uv, "pip", "install", "--offline", "--python", python, spec], cwd=where)
    assert "+ vfjax==" in res.stderr and res.stderr.count("\n + ") == 1, res.stderr
    return venv


@pytest.mark.slow
def test_the_wheel_ships_every_module(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = z.read(metadata).decode()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            assert path.relative_to(ROOT).as_posix() in names
    assert {"vfjax/sweeps.py", "vfjax/formats/wire.py", "features/sim/scene.py"} <= names
    extras = set(re.findall(r"^Provides-Extra: (\S+)$", meta, re.M))
    assert extras == set(PYPROJECT["project"]["optional-dependencies"])
    requires = re.findall(r"^Requires-Dist: (.+)$", meta, re.M)
    assert {_req_name(r) for r in requires if "extra ==" not in r} == declared()


@pytest.mark.slow
def test_the_client_installs_without_jax_or_torch(wheel, tmp_path):
    venv = _venv(wheel, tmp_path)
    python = venv / "bin" / "python"
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    res = _run(
        [python, "-c", "import vfjax.client, vfjax.formats.wire, vfjax.formats.store; "
         "print(vfjax.client.__file__)"],
        cwd=outside,
    )  # fmt: skip
    assert Path(res.stdout.strip()).is_relative_to(venv)
    for heavy in ("jax", "flax", "torch", "lerobot", "matplotlib"):
        res = _run([python, "-c", f"import {heavy}"], cwd=outside, ok=False)
        assert res.returncode != 0 and f"No module named '{heavy}'" in res.stderr
    # The vf shell answers on the core alone.
    assert "sweep" in _run([venv / "bin" / "vf", "--help"], cwd=outside).stdout
    assert "tiny" in _run([venv / "bin" / "vf", "config", "list"], cwd=outside).stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    # the named sweep's five members on a corpus of 8 episodes; the long form on the toy's 24
    "n_episodes",
    [pytest.param(8, id="short"), pytest.param(24, id="full", marks=pytest.mark.long)],
)
def test_the_wheel_with_jax_runs_a_named_sweep_from_a_fresh_venv(wheel, tmp_path, n_episodes):
    from toy import toy_corpus, toy_store

    from vfjax.formats.annotations import EpisodeInfo, write_annotations
    from vfjax.formats.stages import get_task

    venv = _venv(wheel, tmp_path, "jax")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    corpus, anns = toy_corpus(n_episodes=n_episodes)
    toy_store(tmp_path / "store", corpus)
    infos = {
        r.episode: EpisodeInfo(r.episode, r.duration_s, None, r.source) for r in corpus.episodes
    }
    write_annotations(tmp_path / "annotations", anns, infos, get_task("sandwich"))
    vf = venv / "bin" / "vf"
    assert "sweep" in _run([vf, "--help"], cwd=outside).stdout
    res = _run(
        [vf, "sweep", tmp_path / "store", "--out", tmp_path / "sweep", "--sweep", "seeds",
         "--config", "tiny", "--annotations", tmp_path / "annotations",
         "--set", "train.warmup_epochs=0", "--set", "train.max_epochs=1",
         "--set", "data.task=sandwich"],
        cwd=outside, timeout=600,
    )  # fmt: skip
    assert "5 members; results in" in res.stdout
    rows = list(csv.DictReader((tmp_path / "sweep" / "results.csv").open()))
    assert len(rows) == 5
    assert (tmp_path / "sweep" / "results.md").stat().st_size > 0
