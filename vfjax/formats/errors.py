"""The one error base of vfjax: every error a user can cause by what they pass in.

`VfError` subclasses `ValueError`, so code that caught `ValueError` still catches every
subclass. The `vf` command turns any `VfError` (and a plain `ValueError` or
`FileNotFoundError` raised on bad input) into one line `error: ...` and exit code 2
(`vfjax.cli.errors`); the message names the file, the episode and the problem.
"""

from __future__ import annotations


class VfError(ValueError):
    """Bad input or a state on disk that vfjax cannot use; the message says which and why."""

    def cli_message(self) -> str:
        """The text `vf` prints after `error: ` (subclasses with several problems override)."""
        return str(self)


def reason(e: BaseException) -> str:
    """A caught exception as words for the line a user reads, never its repr: a missing key
    is "no field 'x'", an index out of range "an entry is missing", bad JSON says where, and any
    other exception its own message (its kind in words when it has none).

    `tests/test_messages.py` fails on any `{e!r}` or `repr(e)` of a caught exception in the
    messages of `vfjax/` and `features/`; they go through this instead."""
    import json

    if isinstance(e, KeyError):
        key = e.args[0] if e.args else None
        return f"no field {key!r}" if key is not None else "a field is missing"
    if isinstance(e, IndexError):
        return "an entry is missing" + (f": {e}" if str(e) else "")
    if isinstance(e, json.JSONDecodeError):
        return f"not JSON: {e.msg} at line {e.lineno} column {e.colno}"
    text = str(e).strip()
    if text:
        return text
    words = {
        TypeError: "a value of the wrong type",
        ValueError: "a value out of range",
        AttributeError: "a value of the wrong kind",
    }
    return next((w for kind, w in words.items() if isinstance(e, kind)), type(e).__name__)


def disk_full(e: BaseException | None) -> bool:
    """Whether `e`, or an exception it was raised from, is a write that found its disk full
    (ENOSPC as an OSError, or in the text of tensorstore's and Orbax's own errors)."""
    import errno

    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            return True
        text = str(e)
        if "No space left on device" in text or "os_error_code='28'" in text:
            return True
        e = e.__cause__ or e.__context__
    return False
