"""One writer per output: an OS lock that a second `vf` command aimed at the same output meets.

`vf extract`, `vf train`, `vf sweep`, `vf weights`, `vf progress` and `vf export` hold an
exclusive `flock` on a small file beside their output (`.NAME.lock` in the output's parent
directory, so that it outlives the output's own atomic renames and `--force`'s deletion) for as
long as they write. A second command aimed at the same output is refused at once, with a message
naming the process that holds it (its pid, host and command line, which the holder writes into
the file). The kernel releases a `flock` when its process ends, however it ends: a lock left by
a killed process never blocks, and its stale file is simply taken over.

The holder deletes the file before it lets go (a writer that locked a file no longer at its path
tries again, so two writers never hold two files of one name); a killed process leaves its file,
which the next writer takes over. Where the OS has no `flock` (not POSIX) or the output is a URL
(a store on object storage), nothing is locked.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from vfjax.formats.errors import VfError

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None


class OutputBusy(VfError):
    """Another process is writing the same output."""


def lock_path(out: str | Path) -> Path:
    """The lock file of the output `out`: beside it, hidden."""
    out = Path(out).expanduser().absolute()
    return out.parent / f".{out.name}.lock"


def _holder(path: Path) -> str:
    """Who holds the lock, in words, from what the holder wrote into the file."""
    try:
        info = json.loads(path.read_text())
        return f"pid {info['pid']} on {info['host']}, started {info['started']}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not yet said which"


def _lock(path: Path) -> int:
    """An open descriptor of the lock file at `path`, locked, or OutputBusy."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputBusy(_holder(path)) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:  # its holder deleted it as it let go: take a fresh one
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def writing(out: str | Path, what: str = "") -> Iterator[None]:
    """Hold the output `out` for the block, or refuse at once if another process holds it.

    `what`: the command, for the holder's line (default: this process's command line)."""
    if fcntl is None or "://" in str(out):
        yield
        return
    path = lock_path(out)
    made = [d for d in (path.parent, *path.parent.parents) if not d.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = _lock(path)
    except OutputBusy as busy:
        _remove_empty(made)
        raise OutputBusy(
            f"{Path(out)} is being written by another process ({busy}); wait for it to "
            f"finish or stop it, or choose another output"
        ) from None
    try:
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": what or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        }
        os.ftruncate(fd, 0)  # a killed holder's line
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still held: see the module's docstring
        os.close(fd)  # lets go of the lock
        _remove_empty(made)  # the folders made for the lock, if the command left them empty


def _remove_empty(folders: list[Path]) -> None:
    for d in folders:  # deepest first
        with contextlib.suppress(OSError):
            d.rmdir()
