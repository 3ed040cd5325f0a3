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
