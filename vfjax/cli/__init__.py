"""The `vf` command: one subcommand per step of the job, listed in the job's order.

Each step's commands live in a module of this package, imported here by name; a module imports
at its top only typer and stdlib-only modules (`vfjax.config`, `vfjax.formats.errors`), and
numpy, jax, torch, lerobot or MuJoCo inside the command that needs them, so `vf --help`,
`vf config` and a refused argument answer without loading any of them. Errors reach one
handler (`vfjax.cli.errors`): `error: ...` in red on stderr, exit code 2.
"""

from __future__ import annotations

import functools
import inspect
import os
import sys

import typer
from typer.core import TyperGroup

from vfjax.cli import annotate as annotate_cli
from vfjax.cli import annotations, config, demo, evaluate, extract, hub, labels, serve, sim, train
from vfjax.cli import filter as filter_cli
from vfjax.cli import weights as weights_cli
from vfjax.cli.errors import EXIT_ERROR, DiskFullError, handle
from vfjax.formats.errors import disk_full
from vfjax.formats.lock import writing

# The steps of the job, in order, in the panels of `vf --help`: each a command function or a
# group of commands, with the extras of pyproject.toml it needs beyond the core (named when a
# module of them is missing).
SETUP, FEATURES, TRAIN, USE, WHOLE = (
    "1. Set up: your robot's views, its task, the annotations",
    "2. Features: a frozen DINOv3 over every camera view",
    "3. Train: configurations, labels, runs and sweeps",
    "4. Evaluate and use the critic",
    "Data of its own and the whole job",
)
COMMANDS: tuple[tuple[str, object, tuple[str, ...], str], ...] = (
    ("views", extract.views_app, ("torch",), SETUP),  # `views draw` decodes video with torch
    ("task", annotations.task_app, (), SETUP),
    ("annotations", annotations.annotations_app, (), SETUP),
    ("annotate", annotate_cli.annotate, ("annotate",), SETUP),  # aiohttp serves the page
    ("extract", extract.extract, ("torch",), FEATURES),
    ("config", config.config_app, (), TRAIN),
    ("labels", labels.labels_app, ("jax",), TRAIN),
    ("train", train.train, ("jax",), TRAIN),
    ("sweep", train.sweep, ("jax",), TRAIN),
    ("eval", evaluate.eval_, ("jax",), USE),
    ("weights", weights_cli.weights, ("jax",), USE),  # its figure is matplotlib's
    ("progress", weights_cli.progress, ("jax",), USE),
    ("filter", filter_cli.filter_, ("jax", "torch"), USE),  # lerobot's dataset tools write it
    ("export", serve.export, ("jax",), USE),
    ("push", hub.push, ("jax",), USE),  # huggingface_hub is declared with the jax extra
    ("serve", serve.serve, ("torch",), USE),
    ("replay", serve.replay, ("torch",), USE),
    ("sim", sim.sim, ("sim",), WHOLE),
    ("demo", demo.demo, ("jax", "torch", "sim"), WHOLE),
)
EXTRAS = {name: extras for name, _, extras, _ in COMMANDS}
# The commands that write an output, by the option that names it: each holds an OS lock on it
# for as long as it runs (`vfjax.formats.lock`), so a second command aimed at the same output is
# refused at once, naming the first. A sweep's processes other than process 0 write into process
# 0's output and hold nothing; a `--distributed` sweep that leaves its process id to the cluster
# cannot know its rank before JAX starts, and holds nothing either.
WRITES = dict.fromkeys(
    ("extract", "train", "sweep", "weights", "progress", "export", "filter", "sim"), "out"
)


def _holds(command: str, fn):
    """`fn` (a command) run while holding the lock on its output option (WRITES)."""
    option = WRITES[command]

    @functools.wraps(fn)
    def held(*args, **kwargs):
        out = kwargs.get(option)
        primary = not kwargs.get("distributed") or kwargs.get("process_id") == 0
        if out is None or not primary:
            return fn(*args, **kwargs)
        try:
            with writing(out, f"vf {command}"):
                return fn(*args, **kwargs)
        except Exception as e:
            if disk_full(e):  # one line that names the output and says how to go on
                raise DiskFullError(out, command) from e
            raise

    return held


class _Vf(TyperGroup):
    def list_commands(self, ctx) -> list[str]:
        return [name for name, _, _, _ in COMMANDS]

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except DiskFullError as e:
            if not _HARD_EXIT:  # in process (tests, CliRunner): the usual handler
                handle(e, EXTRAS.get(ctx.invoked_subcommand, ()))
            # Orbax's and tensorstore's background threads, whose writes failed too, would
            # print their own tracebacks while the interpreter shuts down: the line, then out.
            typer.secho(f"error: {e.cli_message()}", fg=typer.colors.RED, err=True)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_ERROR)
        except Exception as e:  # a user's error becomes one line; a bug keeps its traceback
            handle(e, EXTRAS.get(ctx.invoked_subcommand, ()))


def _help(fn) -> str:
    """A command's docstring for its --help: each paragraph on one line for the terminal to wrap,
    except indented ones (the examples), kept as written."""
    paragraphs = inspect.getdoc(fn).split("\n\n")
    return "\n\n".join(p if p.startswith("    ") else " ".join(p.split()) for p in paragraphs)


def _reflow(group: typer.Typer) -> None:
    for info in group.registered_commands:
        if info.help is None and info.callback is not None:
            info.help = _help(info.callback)


def _summary(fn) -> str:
    """The first paragraph of a command's docstring on one line, for `vf --help`'s table."""
    return " ".join(inspect.getdoc(fn).split("\n\n")[0].split())


app = typer.Typer(
    cls=_Vf,
    help="vfjax: ValueFormer, a causal transformer value function for robot rollouts.\n\n"
    "The steps of the job on your own LeRobot dataset, in order: views init, task init, "
    "annotations init and check, extract, train (or sweep), eval, weights, export, push, serve, "
    "replay. Every command has --help with an example.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
for _name, _target, _, _panel in COMMANDS:
    if isinstance(_target, typer.Typer):
        _reflow(_target)
        app.add_typer(_target, name=_name, rich_help_panel=_panel)
    else:
        app.command(
            _name, help=_help(_target), short_help=_summary(_target), rich_help_panel=_panel
        )(_holds(_name, _target) if _name in WRITES else _target)


_HARD_EXIT = False  # set by the `vf` console script, never by a caller of `app` in process


def main() -> None:
    global _HARD_EXIT
    _HARD_EXIT = True
    app()
