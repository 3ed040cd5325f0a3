"""Messages in words: no message a user reads carries a caught exception's repr.

`KeyError('length')` names a key, not the problem; `vfjax.formats.errors.reason` says it in
words ("no field 'length'"). The source walk fails on a new `{e!r}`, `repr(e)` or `{e}` of a
KeyError in `vfjax/` and `features/`, where `e` is the name an `except ... as e` bound.
"""

import ast
import json
from pathlib import Path

import pytest

from vfjax.formats.errors import reason

ROOT = Path(__file__).resolve().parents[1]


def _repr_of_caught(tree: ast.AST):
    """(line, text) of each repr of an exception bound by `except ... as NAME` in its handler."""
    for handler in ast.walk(tree):
        if not isinstance(handler, ast.ExceptHandler) or not handler.name:
            continue
        name = handler.name
        caught = handler.type
        kinds = caught.elts if isinstance(caught, ast.Tuple) else [caught]
        only_key = [k for k in kinds if isinstance(k, ast.Name)] == kinds and {
            k.id for k in kinds
        } == {"KeyError"}
        for node in ast.walk(ast.Module(body=handler.body, type_ignores=[])):
            if (
                isinstance(node, ast.FormattedValue)
                and isinstance(node.value, ast.Name)
                and node.value.id == name
                and (node.conversion == ord("r") or (only_key and node.conversion == -1))
            ):
                yield node.lineno, ast.unparse(node)
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id == "repr"
                and [isinstance(a, ast.Name) and a.id == name for a in node.args] == [True]
            ):
                yield node.lineno, ast.unparse(node)


def test_no_message_formats_a_caught_exceptions_repr():
    found = []
    for package in ("vfjax", "features"):
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            found += [f"{path.relative_to(ROOT)}:{n}: {t}" for n, t in _repr_of_caught(tree)]
    assert not found, "say it with vfjax.formats.errors.reason(e):\n" + "\n".join(found)


def test_the_walk_finds_what_it_forbids():
    bad = """
try:
    x = d["k"]
except (KeyError, TypeError) as e:
    raise ValueError(f"no threshold ({e!r})")
try:
    x = d["k"]
except KeyError as err:
    raise ValueError(f"cannot read ({err}) or " + repr(err))
"""
    good = """
try:
    x = d["k"]
except OSError as e:
    raise ValueError(f"cannot read ({e}): {reason(e)}")
"""
    assert [n for n, _ in _repr_of_caught(ast.parse(bad))] == [5, 9, 9]
    assert list(_repr_of_caught(ast.parse(good))) == []


def _raised(f):
    try:
        f()
    except Exception as e:  # the exception as a caller catches it
        return e
    raise AssertionError("nothing raised")


@pytest.mark.parametrize(
    "make, want",
    [
        (lambda: {}["length"], "no field 'length'"),
        (lambda: [][3], "an entry is missing: list index out of range"),
        (lambda: json.loads('{"a": }'), "not JSON: Expecting value at line 1 column 7"),
        (lambda: int("x1"), "invalid literal for int() with base 10: 'x1'"),
        (lambda: (_ for _ in ()).throw(TypeError()), "a value of the wrong type"),
    ],
)
def test_reason_says_the_problem_in_words(make, want):
    assert reason(_raised(make)) == want
