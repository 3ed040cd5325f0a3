"""`vf task` and `vf annotations`: the stage vocabulary of a task, and the annotation tables
beside a dataset (start them, validate them)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import ArgumentError, check

task_app = typer.Typer(
    help="The task's stage vocabulary (a TOML file): start one, check it against reasons.",
    no_args_is_help=True,
)
annotations_app = typer.Typer(
    help="Annotation tables beside a dataset: start them from its episodes, validate them.",
    no_args_is_help=True,
)

# `--task` and `--task-file`, the same two flags wherever a command needs the stage vocabulary.
TaskName = Annotated[
    str | None,
    typer.Option(
        help="A built-in task: sandwich, transfer-cube or insertion (default: the annotation "
        "directory's task.toml, else what the command names)."
    ),
]
TaskFile = Annotated[
    Path | None,
    typer.Option(help="A task of your own as TOML (`vf task init`); overrides --task."),
]


def task_stages(task: str | None, task_file: Path | None, directories=(), default=None):
    """The stage vocabulary: the user's TOML file, else a named task, else the one the annotation
    `directories` declare (their task.toml; all that declare one must agree), else `default`
    (a task name); ArgumentError when none of these gives one."""
    from vfjax.formats.annotations import TASK_FILE, directory_task
    from vfjax.formats.stages import get_task, load_task

    if task_file is not None:
        return load_task(task_file)
    if task is not None:
        return get_task(task)
    declared = {d: t for d in directories if (t := directory_task(d)) is not None}
    if len({t for t in declared.values()}) > 1:
        names = ", ".join(f"{d}: {t.name!r}" for d, t in declared.items())
        raise ArgumentError(f"the annotation directories declare different tasks ({names})")
    if declared:
        return next(iter(declared.values()))
    if default is not None:
        return get_task(default)
    raise ArgumentError(
        "no task: pass --task (sandwich, transfer-cube, insertion) or --task-file FILE "
        f"(`vf task init` writes one), or put the file at {Path(*directories[:1], TASK_FILE)}"
    )


@task_app.command("init")
def task_init(
    out: Annotated[
        Path,
        typer.Option(
            help="TOML file to write (DATASET/annotations/task.toml makes it the dataset's task)."
        ),
    ],
    name: Annotated[str, typer.Option(help="The task's name.")] = "my-task",
    stages: Annotated[
        str,
        typer.Option(
            help="The stages in the order they are done, comma-separated "
            "(e.g. reach,grasp,lift,place)."
        ),
    ] = "reach,grasp,lift,place",
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
) -> None:
    """Write a task file to fill in: the stages, a synonym list per stage, an example rule.

    A failure's free-text reason ("dropped the bottle") is matched to the stage that failed; the
    stages before it count as done (docs/annotations.md). Example:

        vf task init --out DATASET/annotations/task.toml --name pick-bottle --stages reach,grasp,lift
    """
    from vfjax.formats import atomic
    from vfjax.formats.stages import PhraseRule, TaskStages

    check(force or not out.exists(), f"{out} exists; pass --force to overwrite it")
    names = tuple(s.strip() for s in stages.split(",") if s.strip())
    check(len(names) >= 1, f"--stages {stages!r}: name at least one stage")
    task = TaskStages(
        name=name,
        stages=names,
        keywords={s: () for s in names},
        rules=(PhraseRule(r"\b(drop\w*|slip\w*|fell|lost)\b", min(len(names) - 1, 2)),),
    )
    text = (
        "# A task's stage vocabulary (docs/annotations.md). stages: in the order they are done;\n"
        "# a reason naming stage i means stages 0..i-1 were done. keywords: synonyms per stage\n"
        "# (whole words; the stage name itself always counts). rules: regexes tried first, each\n"
        "# giving stages_done outright (the example: a dropped object had been grasped).\n"
        + task.to_toml()
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out, text)
    typer.echo(f"wrote {out} (task {name!r}, {len(names)} stages); check it with vf task check")


@task_app.command("check")
def task_check(
    task_file: Annotated[Path, typer.Argument(help="A task file (TOML).", show_default=False)],
    reason: Annotated[
        list[str] | None,
        typer.Option(help="A failure reason to match, repeatable: prints its stages_done."),
    ] = None,
) -> None:
    """Validate a task file and show what failure reasons it reads.

    Example:

        vf task check task.toml --reason "dropped the bottle" --reason "missed the grasp"
    """
    from vfjax.formats.stages import StageMatchError, load_task

    task = load_task(task_file)
    typer.echo(f"{task_file}: task {task.name!r}, {task.n_stages} stages: {', '.join(task.stages)}")
    bad = 0
    for text in reason or []:
        try:
            typer.echo(f"  {text!r}: stages_done {task.match(text)}")
        except StageMatchError as e:
            typer.echo(f"  {text!r}: {e}")
            bad += 1
    if bad:
        raise ArgumentError(f"{bad} of {len(reason)} reason(s) match no single stage")


def _directory(dataset: Path, annotations: Path | None) -> Path:
    return annotations if annotations is not None else dataset / "annotations"


DatasetArg = Annotated[
    Path,
    typer.Argument(help="A local LeRobot dataset (v2.0, v2.1 or v3.0).", show_default=False),
]
AnnotationsDir = Annotated[
    Path | None,
    typer.Option(
        help="Directory of failures.csv, intervals.csv, severity.csv (default: DATASET/annotations)."
    ),
]


@annotations_app.command("init")
def annotations_init(
    dataset: DatasetArg,
    annotations: AnnotationsDir = None,
) -> None:
    """Start the annotation tables: intervals.csv with a row per episode (its duration, outcome
    unknown) and empty failures.csv and severity.csv, to fill in.

    Watch each episode, set its outcome (success or failure), its mistake intervals and, for a
    failure, a reason; t_fail goes in failures.csv. Existing tables are never overwritten.
    Example:

        vf annotations init DATASET && vf annotations check DATASET --task-file task.toml
    """
    from vfjax.formats.annotations import write_template
    from vfjax.formats.lerobot import open_dataset, read_lerobot_episodes, resolve_dataset

    dataset = resolve_dataset(dataset)  # a repo id: LeRobot's local cache
    episodes = read_lerobot_episodes(dataset)  # with the outcomes the dataset records
    ds = open_dataset(dataset)
    directory = _directory(dataset, annotations)
    written = write_template(directory, episodes)
    unknown = sum(v.outcome is None for v in episodes.values())
    typer.echo(
        f"wrote {', '.join(str(p) for p in written)}: {len(episodes)} episodes, "
        f"{unknown} of unknown outcome to annotate"
    )
    camera = ds.video_keys[0] if ds.video_keys else None
    if camera is not None:
        first = ds.episodes[0].videos.get(camera)
        if first is not None:
            where = f" from {first.start_s:g} s" if first.start_s else ""
            typer.echo(
                f"episode {ds.episodes[0].episode_index}'s video ({camera}): {first.path}{where}; "
                "times in the tables are seconds from the episode's first frame"
            )


@annotations_app.command("check")
def annotations_check(
    dataset: DatasetArg,
    annotations: AnnotationsDir = None,
    task: TaskName = None,
    task_file: TaskFile = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Source tag of the dataset (expert, rollout, hil); unannotated "
            "episodes of an expert dataset count as successes."
        ),
    ] = None,
) -> None:
    """Validate the annotation tables against the dataset and summarise them.

    Example:

        vf annotations check DATASET --task-file task.toml
    """
    import dataclasses
    from collections import Counter

    from vfjax.formats.annotations import read_annotations
    from vfjax.formats.lerobot import read_lerobot_episodes, resolve_dataset
    from vfjax.formats.store import SOURCE_TAGS

    check(
        source is None or source in SOURCE_TAGS,
        f"--source must be one of {', '.join(SOURCE_TAGS)}, not {source!r}",
    )
    dataset = resolve_dataset(dataset)  # a repo id: LeRobot's local cache
    episodes = read_lerobot_episodes(dataset)  # a missing dataset is named before its tables
    directory = _directory(dataset, annotations)
    check(
        directory.is_dir(),
        f"{directory}: no annotation directory (`vf annotations init {dataset}` starts one)",
    )
    stages = task_stages(task, task_file, [directory])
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
