"""The layering, read from the source: every import of every module (function-level included).

formats (`vfjax.formats.*`) and the light client (`vfjax.client`): no jax-side or torch-side
library, no `features`, nothing of vfjax outside the formats. The JAX core (every other
`vfjax.*` but the app): no torch-side library, no `features`, no `vfjax.cli`. `features.*`: no
jax-side library, from vfjax only the formats and the client. Only the app (`vfjax.cli.*`) imports
both sides; experiments/ may import anything but never edit `sys.path`. No import cycle among
vfjax modules, and `vfjax.config` is a leaf (of vfjax it imports only the error base,
`vfjax.formats.errors`). The checker is static (ast, nothing imported), so a function-level or
string import (`importlib.import_module("...")`) counts like a top-level one.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vfjax", "features", "experiments")

JAX_SIDE = frozenset({"jax", "jaxlib", "flax", "optax", "orbax", "chex"})
TORCH_SIDE = frozenset(
    {"torch", "torchvision", "transformers", "lerobot", "safetensors", "mujoco", "av",
     "torchcodec", "gym_aloha", "datasets"}
)  # fmt: skip


@dataclass(frozen=True)
class Edge:
    module: str  # the importing module, dotted
    imported: str  # the imported module, dotted (relative imports resolved)
    line: int

    def __str__(self) -> str:
        return f"{self.module} -> {self.imported} (line {self.line})"


def module_names(root: Path) -> dict[str, Path]:
    """Dotted name -> file of every module under the scanned folders of `root`."""
    names = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names[".".join(parts)] = path
    return names


def _string_import(node: ast.Call) -> str | None:
    """The module of `importlib.import_module("x")` / `import_module("x")` / `__import__("x")`."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name in ("import_module", "__import__") and node.args:
        arg = node.args[0]
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            return arg.value
    return None


def imports_of(module: str, path: Path, known: set[str]) -> list[Edge]:
    """Every import in the file, at any depth. `from a import b` is an edge to `a.b` where that
    is a module of the tree (a submodule), else to `a` (a name defined in `a`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    edges = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            edges += [Edge(module, a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for a in node.names:
                sub = f"{target}.{a.name}"
                edges.append(Edge(module, sub if sub in known else target, node.lineno))
        elif isinstance(node, ast.Call) and (name := _string_import(node)):
            edges.append(Edge(module, name, node.lineno))
    return sorted(set(edges), key=lambda e: (e.line, e.imported))


def layer(module: str) -> str:
    if module == "vfjax.client" or module.startswith("vfjax.formats"):
        return "formats"
    if module == "vfjax.cli" or module.startswith("vfjax.cli."):
        return "app"
    top = module.split(".")[0]
    return "core" if top == "vfjax" else top  # "features" or "experiments"


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def forbidden(edge: Edge) -> str | None:
    """Why `edge` breaks the layering, or None."""
    top = edge.imported.split(".")[0]
    target, source = edge.imported, layer(edge.module)
    if source == "formats":
        if top in JAX_SIDE | TORCH_SIDE:
            return "formats and the client import no jax-side or torch-side library"
        if top == "features":
            return "formats and the client import nothing of features"
        if top == "vfjax" and not _within(target, "vfjax.formats"):
            return "formats and the client import nothing of vfjax outside the formats"
    elif source == "core":
        if top in TORCH_SIDE:
            return "the JAX core imports no torch-side library"
        if top == "features":
            return "the JAX core imports nothing of features"
        if _within(target, "vfjax.cli"):
            return "the JAX core imports nothing of the app (vfjax.cli)"
        if edge.module == "vfjax.config" and top == "vfjax" and target != "vfjax.formats.errors":
            return "vfjax.config is a leaf: it imports nothing of vfjax but the error base"
    elif source == "features":
        if top in JAX_SIDE:
            return "features imports no jax-side library"
        if top == "vfjax" and layer(target) != "formats":
            return "features imports from vfjax only the formats and the client"
    return None


def sys_path_edits(path: Path) -> list[int]:
    """Lines that change `sys.path` (a call of a method on it, an assignment to it, or
    `site.addsitedir`)."""

    def is_sys_path(node) -> bool:
        return (
            isinstance(node, ast.Attribute)
            and node.attr == "path"
            and isinstance(node.value, ast.Name)
            and node.value.id == "sys"
        )

    lines = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            if is_sys_path(node.func.value) or node.func.attr == "addsitedir":
                lines.append(node.lineno)
        elif isinstance(node, ast.Assign | ast.AugAssign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(is_sys_path(t) or is_sys_path(getattr(t, "value", None)) for t in targets):
                lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and node.module == "sys":
            if any(a.name == "path" for a in node.names):
                lines.append(node.lineno)
    return sorted(set(lines))


def cycles(edges: list[Edge]) -> list[list[Edge]]:
    """The import cycles among vfjax modules: for each strongly connected component of more
    than one module (or a module importing itself), the edges inside it."""
    graph: dict[str, list[Edge]] = {}
    for e in edges:
        if _within(e.module, "vfjax") and _within(e.imported, "vfjax"):
            graph.setdefault(e.module, []).append(e)
            graph.setdefault(e.imported, [])
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for e in graph[v]:
            w = e.imported
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            components.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    found = []
    for comp in components:
        inside = [e for m in sorted(comp) for e in graph[m] if e.imported in comp]
        if len(comp) > 1 or inside:
            found.append(inside)
    return found


def check(root: Path) -> list[str]:
    """Every violation in the tree at `root`, one line each (empty: the layering holds)."""
    names = module_names(root)
    known = set(names)
    edges = [e for m, p in names.items() for e in imports_of(m, p, known)]
    problems = [f"{e}: {why}" for e in edges if (why := forbidden(e))]
    for m, p in names.items():
        if layer(m) == "experiments":
            problems += [f"{m} edits sys.path (line {n})" for n in sys_path_edits(p)]
    for cycle in cycles(edges):
        members = ", ".join(sorted({e.module for e in cycle}))
        problems += [f"{e}: an import cycle ({members})" for e in cycle]
    return problems


def test_the_tree_keeps_its_layers():
    problems = check(ROOT)
    assert not problems, f"{len(problems)} forbidden edge(s):\n" + "\n".join(problems)


def test_the_walk_sees_every_package_and_function_level_imports():
    names = module_names(ROOT)
    assert {"vfjax.config", "vfjax.formats.store", "vfjax.client", "vfjax.cli", "vfjax.train"} <= (
        set(names)
    )
    assert {layer(m) for m in names} == {"formats", "core", "app", "features", "experiments"}
    # vfjax.run imports the model inside load_best_params only.
    lines = names["vfjax.run"].read_text().splitlines()
    line = 1 + lines.index("    from vfjax.model import init_params")
    assert Edge("vfjax.run", "vfjax.model", line) in imports_of(
        "vfjax.run", names["vfjax.run"], set(names)
    )


# ----------------------------------------------------------------- the checker on a fake tree


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for package in PACKAGES:
        (root / package).mkdir(exist_ok=True)
    return root


CLEAN = {
    "vfjax/__init__.py": "",
    "vfjax/config.py": "import dataclasses\nfrom vfjax.formats.errors import VfError\n",
    "vfjax/formats/__init__.py": "",
    "vfjax/formats/store.py": "import numpy\nfrom . import errors\n",
    "vfjax/formats/errors.py": "",
    "vfjax/client.py": "from vfjax.formats import wire\nimport websockets\n",
    "vfjax/formats/wire.py": "import msgpack\n",
    "vfjax/train.py": "import jax\nfrom vfjax import config\nfrom vfjax.formats.store import X\n",
    "vfjax/labels.py": "import jax.numpy as jnp\n",
    "vfjax/cli/__init__.py": "def train():\n    import features.extract\n    import vfjax.train\n",
    "features/__init__.py": "",
    "features/extract.py": "import torch\nfrom vfjax.formats import store\nfrom vfjax import client\n",
    "experiments/exp.py": "import jax, torch, features.extract, vfjax.cli\n",
}


def test_a_clean_fake_tree_passes(tmp_path):
    assert check(_tree(tmp_path, CLEAN)) == []


@pytest.mark.parametrize(
    ("name", "text", "want"),
    [
        # formats: a function-level torch-side import, a jax import, an import of the core
        ("vfjax/formats/store.py", "import numpy\n\ndef f():\n    import lerobot.datasets\n",
         "vfjax.formats.store -> lerobot.datasets (line 4)"),
        ("vfjax/formats/wire.py", "import msgpack\nfrom jax import numpy\n",
         "vfjax.formats.wire -> jax (line 2)"),
        ("vfjax/formats/store.py", "from .. import labels\n",
         "vfjax.formats.store -> vfjax.labels (line 1)"),
        ("vfjax/client.py", "import vfjax.config\n", "vfjax.client -> vfjax.config (line 1)"),
        # core: torch side, features, the app, a non-leaf config
        ("vfjax/train.py", "import jax\n\n\ndef f():\n    from transformers import AutoModel\n",
         "vfjax.train -> transformers (line 5)"),
        ("vfjax/train.py", "import features.extract\n", "vfjax.train -> features.extract (line 1)"),
        ("vfjax/labels.py", "from vfjax.cli import demo\n", "vfjax.labels -> vfjax.cli (line 1)"),
        ("vfjax/train.py", "import importlib\nimportlib.import_module('features.extract')\n",
         "vfjax.train -> features.extract (line 2)"),
        ("vfjax/config.py", "from vfjax.formats import store\n",
         "vfjax.config -> vfjax.formats.store (line 1)"),
        # features: jax, the core
        ("features/extract.py", "def f():\n    import flax.linen\n",
         "features.extract -> flax.linen (line 2)"),
        ("features/extract.py", "from vfjax.train import f\n",
         "features.extract -> vfjax.train (line 1)"),
        # experiments: sys.path
        ("experiments/exp.py", "import sys\nsys.path.insert(0, 'x')\n",
         "experiments.exp edits sys.path (line 2)"),
        ("experiments/exp.py", "import sys\nsys.path += ['x']\n",
         "experiments.exp edits sys.path (line 2)"),
    ],
)  # fmt: skip
def test_a_forbidden_import_added_to_the_fake_tree_is_caught(tmp_path, name, text, want):
    problems = check(_tree(tmp_path, {**CLEAN, name: text}))
    assert len(problems) == 1 and problems[0].startswith(want), problems


def test_a_forbidden_import_added_to_a_copy_of_this_tree_is_caught(tmp_path):
    import shutil

    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("*.pyc"))
    before = set(check(tmp_path))
    store = tmp_path / "vfjax" / "formats" / "store.py"
    n = len(store.read_text().splitlines())
    store.write_text(store.read_text() + "\n\ndef _peek():\n    import jax.numpy\n")
    added = set(check(tmp_path)) - before
    assert added == {
        f"vfjax.formats.store -> jax.numpy (line {n + 4}): formats and the client import no "
        "jax-side or torch-side library"
    }


def test_an_import_cycle_is_caught_with_both_edges(tmp_path):
    files = {
        **CLEAN,
        "vfjax/report.py": "from vfjax.evaluate import Predictions\n",
        "vfjax/evaluate.py": "import numpy\n\n\ndef run():\n    from vfjax.report import write\n",
    }
    assert check(_tree(tmp_path, files)) == [
        "vfjax.evaluate -> vfjax.report (line 5): an import cycle (vfjax.evaluate, vfjax.report)",
        "vfjax.report -> vfjax.evaluate (line 1): an import cycle (vfjax.evaluate, vfjax.report)",
    ]
