"""`vf annotations check`: validate the annotation tables beside a dataset, and summarise them."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import check
from vfjax.config import DataConfig

annotations_app = typer.Typer(
    help="Annotation tables beside a dataset: validate them.", no_args_is_help=True
)


def task_stages(task: str, task_file: Path | None):
    """The stage vocabulary: a TOML file of the user's, else a named task."""
    from vfjax.formats.stages import get_task, load_task

    return load_task(task_file) if task_file is not None else get_task(task)


@annotations_app.command("check")
def annotations_check(
    dataset: Annotated[Path, typer.Argument(help="A local LeRobot dataset (v2.0, v2.1 or v3.0).")],
    annotations: Annotated[
        Path | None,
        typer.Option(
            help="Directory of failures.csv, intervals.csv, severity.csv "
            "(default: DATASET/annotations)."
        ),
    ] = None,
    task: Annotated[
        str,
        typer.Option(
            help="Stage vocabulary for free-text reasons (sandwich, transfer-cube, insertion)."
        ),
    ] = DataConfig.task,
    task_file: Annotated[
        Path | None, typer.Option(help="A task of your own as TOML (overrides --task).")
    ] = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Source tag of the dataset (expert, rollout, hil); unannotated "
            "episodes of an expert dataset count as successes."
        ),
    ] = None,
) -> None:
    """Validate the annotation tables against the dataset and summarise them."""
    import dataclasses
    from collections import Counter

    from vfjax.formats.annotations import read_annotations
    from vfjax.formats.lerobot import read_lerobot_episodes
    from vfjax.formats.store import SOURCE_TAGS

    directory = annotations if annotations is not None else dataset / "annotations"
    check(directory.is_dir(), f"{directory}: no annotation directory")
    check(
        source is None or source in SOURCE_TAGS,
        f"--source must be one of {', '.join(SOURCE_TAGS)}, not {source!r}",
    )
    stages = task_stages(task, task_file)
    episodes = read_lerobot_episodes(dataset)
    if source is not None:
        episodes = {k: dataclasses.replace(v, source=source) for k, v in episodes.items()}
    result = read_annotations(directory, episodes, stages)
    anns = result.episodes.values()
    failures = [a for a in anns if a.outcome == "failure"]
    recovered = [a for a in anns if a.outcome == "success" and a.intervals]
    done = Counter(a.stages_done for a in failures)
    typer.echo(
        f"{dataset}: {len(episodes)} episodes; task {stages.name!r} ({stages.n_stages} stages)"
    )
    typer.echo(
        f"  outcome known: {len(result.episodes)} ({len(anns) - len(failures)} success, "
        f"{len(failures)} failure)"
    )
    typer.echo(
        "  failures by stages done: "
        + (
            ", ".join(
                f"{k if k is not None else 'unannotated'}: {v}"
                for k, v in sorted(done.items(), key=str)
            )
            or "none"
        )
    )
    typer.echo(
        f"  mistake intervals: {sum(len(a.intervals) for a in anns)} "
        f"({len(recovered)} successful episodes with a recovered mistake)"
    )
    if result.unknown:
        shown = ", ".join(map(str, result.unknown[:20])) + (
            " ..." if len(result.unknown) > 20 else ""
        )
        typer.echo(f"  outcome unknown, left out: {len(result.unknown)} episode(s): {shown}")
