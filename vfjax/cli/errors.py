"""The one error handler of `vf`: what a user caused becomes one red line `error: ...`, exit 2.

Every vfjax error subclasses `vfjax.formats.errors.VfError` and says what to print in
`cli_message()`. Besides those, a user's input can still reach `vf` as a plain ValueError (from
library checks that predate the common base), as an OSError on a path they named, or as a
missing optional dependency (the extra to install is named). Anything else is a bug and keeps
its traceback.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import NoReturn

import typer

from vfjax.formats.errors import VfError

EXIT_ERROR = 2
OUR_PACKAGES = ("vfjax", "features")


class ArgumentError(VfError):
    """A flag or argument whose value the command cannot use."""


def fail(message: str) -> NoReturn:
    """Refuse an argument: `message` names the flag and what it must be."""
    raise ArgumentError(message)


def check(ok: bool, message: str) -> None:
    """`fail(message)` unless `ok`."""
    if not ok:
        fail(message)


# What each writing command leaves when its disk fills, and how to go on (tests/test_disk_full.py
# runs extract, train, sweep, weights and export on a full filesystem; docs/reliability.md says
# which rest on their atomic writes alone).
AFTER_DISK_FULL = {
    "extract": "rerun the same command: it resumes after the last finished episode",
    "train": "rerun it with --resume: it continues from the last complete checkpoint",
    "sweep": "rerun it with --resume: it continues from the last complete checkpoint",
}
AFTER_WRITTEN_WHOLE = (
    "rerun it: the output is written whole or not at all, and one already there is not "
    "replaced until the new one is complete"
)


class DiskFullError(VfError):
    """The disk holding a command's output filled up while the command wrote it."""

    def __init__(self, out, command: str):
        self.out, self.command = Path(out), command
        free = _free(self.out)
        after = AFTER_DISK_FULL.get(command, AFTER_WRITTEN_WHOLE)
        super().__init__(
            f"{out}: no space left on its disk while `vf {command}` wrote it"
            + (f" ({free} free now)" if free else "")
            + f"; free some space and {after}"
        )


def _free(path: Path) -> str | None:
    for p in (path, *path.parents):
        if p.exists():
            n = shutil.disk_usage(p).free
            return f"{n / 2**20:.1f} MiB" if n < 2**30 else f"{n / 2**30:.1f} GiB"
    return None


def message(e: BaseException, extras: tuple[str, ...] = ()) -> str | None:
    """The line `vf` prints for an error the user can fix, or None for a bug.

    `extras`: the extras of pyproject.toml the failing command needs; a module missing while it
    runs is taken for one of them not installed.
    """
    if isinstance(e, VfError):
        return e.cli_message()
    if isinstance(e, ModuleNotFoundError):
        root = (e.name or "").split(".")[0]
        if not extras or not root or root in OUR_PACKAGES:
            return None
        listed = extras[0] if len(extras) == 1 else ", ".join(extras[:-1]) + " and " + extras[-1]
        return (
            f"{root} is not installed (this command needs the {listed} "
            f"extra{'s' if len(extras) > 1 else ''}): pip install 'vfjax[{','.join(extras)}]'"
        )
    if isinstance(e, ValueError):
        return str(e)
    if isinstance(e, OSError):
        if e.filename is not None and e.strerror:
            return f"{e.filename}: {e.strerror}"
        return str(e)
    return None


def handle(e: Exception, extras: tuple[str, ...] = ()) -> NoReturn:
    """Print the error of a user's input and exit with EXIT_ERROR; re-raise a bug."""
    text = message(e, extras)
    if text is None:
        raise e
    typer.secho(f"error: {text}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=EXIT_ERROR) from None
