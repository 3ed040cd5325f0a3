"""`vf config list` and `vf config show`: the registry of named configurations (no jax)."""

from __future__ import annotations

from typing import Annotated

import typer

config_app = typer.Typer(help="The registry of named configurations.", no_args_is_help=True)

# `--set section.field=value`, the same flag wherever a configuration is chosen.
SetOverrides = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a field: section.field=value (repeatable)."),
]


@config_app.command("list")
def config_list() -> None:
    """List the named configurations with a one-line description each.

    Example:

        vf config list
    """
    from vfjax.config import CONFIGS

    for name, cfg in CONFIGS.items():
        typer.echo(f"{name:22s} {cfg.description}")


@config_app.command("show")
def config_show(
    name: Annotated[str, typer.Argument(help="A name from `vf config list`.")],
    set_: SetOverrides = None,
) -> None:
    """Print a configuration as JSON, after any --set overrides (validated).

    Example:

        vf config show paper-live --set model.nominal_horizon_s=40
    """
    from vfjax.config import get_config, override

    typer.echo(override(get_config(name), set_ or []).to_json())
