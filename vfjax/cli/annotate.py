"""`vf annotate`: annotate one's own rollouts in the browser (docs/annotations.md).

The command opens the datasets and the run here and hands them to the web application,
`vfjax.annotate.server` (aiohttp, imported inside the command: the `annotate` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.annotations import TaskFile, TaskName, task_stages
from vfjax.cli.errors import check

DEFAULT_PORT = 8790


def annotate(
    datasets: Annotated[
        list[Path],
        typer.Argument(
            help="Local LeRobot datasets (v2.0, v2.1 or v3.0); each one's tables are "
            "DATASET/annotations/.",
            show_default=False,
        ),
    ],
    run: Annotated[
        Path | None,
        typer.Option(
            help="A trained run that `vf eval` evaluated: its V_mc and p_fail are drawn on the "
            "timeline, its alert onsets offered as t_fail, and the episodes can be ordered by "
            "where it disagrees with the annotations."
        ),
    ] = None,
    host: Annotated[
        str, typer.Option(help="Address to listen on; one other than loopback needs --api-key.")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on (0: any free one).")] = DEFAULT_PORT,
    api_key: Annotated[
        str | None,
        typer.Option(
            help="A secret every request must carry (open the printed URL, which holds it); "
            "required to listen beyond this machine. The same option name as vf serve's."
        ),
    ] = None,
    token: Annotated[
        str | None,
        typer.Option(hidden=True, help="The former name of --api-key (deprecated)."),
    ] = None,
    task: TaskName = None,
    task_file: TaskFile = None,
) -> None:
    """Annotate episodes in the browser: outcome, t_fail with its reason, mistake intervals.

    Plays every camera of an episode in sync, with the dataset's takeover segments on the
    timeline, and writes failures.csv, intervals.csv and severity.csv on every change through the
    validator of `vf annotations check` (an edit it refuses is shown, not written; tables
    changed on disk since the page loaded them are not overwritten). Keys: ? in the page.
    Example:

        vf annotate DATASET --task-file task.toml --run RUN
    """
    import secrets

    from vfjax.annotate import server
    from vfjax.formats.lerobot import resolve_dataset

    check(0 <= port <= 65535, f"--port {port} is not a port (0 to 65535)")
    if token is not None:  # one name for one secret, as vf serve's; the old one for a release
        check(
            api_key is None or api_key == token,
            "--token and --api-key are one secret under two names (--token is the former "
            "name): give --api-key alone",
        )
        typer.echo(
            "warning: --token is deprecated and goes in the next release: use --api-key "
            "(the name vf serve uses for its secret)",
            err=True,
        )
        api_key = token
    token = api_key
    check(token is None or len(token) >= 8, "--api-key must be at least 8 characters")
    local = server.is_loopback(host)
    check(
        local or token is not None,
        f"--host {host} would let other machines open the annotation page and rewrite the "
        f"tables: pass --api-key SECRET (for instance --api-key {secrets.token_urlsafe(12)}), "
        "or listen on 127.0.0.1",
    )
    roots = [resolve_dataset(d) for d in datasets]
    twice = sorted({str(r) for r in roots if roots.count(r) > 1})
    check(not twice, f"a dataset is given twice: {', '.join(twice)}")
    opened = []
    for i, root in enumerate(roots):
        directory = root / "annotations"
        stages = task_stages(task, task_file, [directory])
        opened.append(server.open_annotated(i, root, stages, directory))
    if run is not None:
        for note in server.attach_run(run, opened):
            typer.echo(f"warning: --run {run}: {note}", err=True)
    app = server.make_app(opened, token=token, local=local)

    def started(url: str) -> None:
        shown = server.page_url(url, token)
        n = sum(len(d.episodes) for d in opened)
        typer.echo(f"vf annotate: {len(opened)} dataset(s), {n} episodes at {shown}", err=False)
        typer.echo("  (Ctrl-C stops; every change is already saved)")

    server.serve(app, host, port, on_start=started)
