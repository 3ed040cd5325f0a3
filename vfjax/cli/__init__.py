"""The `vf` command: one subcommand per step of the job, listed in the job's order.

Each step's commands live in a module of this package, imported here by name; a module imports
at its top only typer and stdlib-only modules (`vfjax.config`, `vfjax.formats.errors`), and
numpy, jax, torch, lerobot or MuJoCo inside the command that needs them, so `vf --help`,
`vf config` and a refused argument answer without loading any of them. Errors reach one
handler (`vfjax.cli.errors`): `error: ...` in red on stderr, exit code 2.
"""

from __future__ import annotations

import inspect

import typer
from typer.core import TyperGroup

from vfjax.cli import annotations, config, demo, evaluate, extract, labels, serve, sim, train
from vfjax.cli import weights as weights_cli
from vfjax.cli.errors import handle

# The steps of the job, in order: each a command function or a group of commands, with the
# extras of pyproject.toml it needs beyond the core (named when a module of them is missing).
COMMANDS: tuple[tuple[str, object, tuple[str, ...]], ...] = (
    ("views", extract.views_app, ("torch",)),
    ("annotations", annotations.annotations_app, ()),
    ("extract", extract.extract, ("torch",)),
    ("labels", labels.labels_app, ("jax",)),
    ("train", train.train, ("jax",)),
    ("sweep", train.sweep, ("jax",)),
    ("eval", evaluate.eval_, ("jax",)),
    ("weights", weights_cli.weights, ("jax",)),  # its figure is matplotlib's
    ("export", serve.export, ("jax",)),
    ("serve", serve.serve, ("torch",)),
    ("replay", serve.replay, ("torch",)),
    ("sim", sim.sim, ("sim",)),
    ("demo", demo.demo, ("jax", "torch", "sim")),
    ("config", config.config_app, ()),
)
EXTRAS = {name: extras for name, _, extras in COMMANDS}


class _Vf(TyperGroup):
    def list_commands(self, ctx) -> list[str]:
        return [name for name, _, _ in COMMANDS]

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except Exception as e:  # a user's error becomes one line; a bug keeps its traceback
            handle(e, EXTRAS.get(ctx.invoked_subcommand, ()))


def _summary(fn) -> str:
    """The first paragraph of a command's docstring on one line, for `vf --help`'s table."""
    return " ".join(inspect.getdoc(fn).split("\n\n")[0].split())


app = typer.Typer(
    cls=_Vf,
    help="vfjax: ValueFormer, a causal transformer value function for robot rollouts.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
for _name, _target, _ in COMMANDS:
    if isinstance(_target, typer.Typer):
        app.add_typer(_target, name=_name)
    else:
        app.command(_name, short_help=_summary(_target))(_target)


def main() -> None:
    app()
