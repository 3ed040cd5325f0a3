"""`vf weights`: per-frame policy-training weights from a run's predictions (docs/weights.md).

Only typer at the top level (`vf` starts without numpy); numpy and pyarrow are imported when
the command runs. One option per `WeightParams` field, named as the field and with its default:
the command builds WeightParams from the options by field name, and tests/test_weights.py checks
every field's option and default against the dataclass.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import fail as _fail

# The policies of the pinned lerobot (0.4.4) whose `forward` takes `reduction`, which
# `lerobot-train --use_rabc=true` calls (tests/test_lerobot_train.py checks the installed
# lerobot against this list, and docs/weights.md names the same); ACT and Diffusion do not.
RABC_POLICIES = ("pi0", "pi05", "smolvla")
# ACT with a per-sample loss, a lerobot policy plugin of this project (features/lerobot_policy).
PLUGIN_ARGS = "--policy.discover_packages_path=features.lerobot_policy --policy.type=act_weighted"


def rabc_hint(progress_file: Path | str) -> list[str]:
    """The lines `vf progress` closes with: the RA-BC command in both of lerobot's flag forms,
    and the policies that can take it."""
    return [
        "  RA-BC in lerobot-train, lerobot 0.4.x (the pinned 0.4.4):",
        f"    lerobot-train ... --use_rabc=true --rabc_progress_path={progress_file} "
        "--rabc_head_mode=sparse",
        "  lerobot >= 0.6:",
        f"    lerobot-train ... --sample_weighting.type=rabc "
        f"--sample_weighting.progress_path={progress_file} --sample_weighting.head_mode=sparse",
        f"  the policy's forward must take reduction: {', '.join(RABC_POLICIES)} in lerobot 0.4.4, "
        f"or ACT as this project's plugin ({PLUGIN_ARGS}); docs/weights.md",
    ]


def _join(run: Path, dataset: Path, dataset_index: int | None):
    """(predictions file, run directory or None, frame table, dataset index, Joined): a run's
    (or a predictions file's) answers held onto every frame of DATASET."""
    from vfjax import sidecar as S
    from vfjax.formats import predictions as P
    from vfjax.formats.errors import VfError
    from vfjax.formats.lerobot import read_frame_table, resolve_dataset
    from vfjax.weights import WeightsError

    if run.is_file():
        predictions, run_dir = run, None
    else:
        predictions, run_dir = run / "eval" / P.PREDICTIONS_FILE, run
    try:
        preds = P.read_predictions(predictions)
        dataset = resolve_dataset(dataset)  # a repo id: LeRobot's local cache
        frames = read_frame_table(dataset)
        ids = sorted(set(preds["dataset"].tolist()))
        if dataset_index is None:
            dataset_index = S.resolve_dataset(preds, dataset, run_dir)
        elif dataset_index not in ids:
            raise WeightsError(
                f"{predictions}: no rows of --dataset-index {dataset_index} "
                f"(it holds {', '.join(map(str, ids))})"
            )
        joined = S.join(frames, preds, dataset_index, str(predictions))
    except VfError as e:
        _fail(str(e))
    return predictions, run_dir, frames, dataset_index, joined


RunArg = Annotated[
    Path,
    typer.Argument(
        help="Run directory evaluated by `vf eval` (reads RUN/eval/predictions.parquet), "
        "or a predictions parquet itself."
    ),
]
DatasetIndex = Annotated[
    int | None,
    typer.Option(
        help="Which of the store's datasets DATASET is (its source order); default: the only "
        "one in the predictions, or the one the run's store header names."
    ),
]


def weights(
    run: RunArg,
    dataset: Annotated[
        Path, typer.Option(help="The LeRobot dataset (v2.0, v2.1, v3.0) to weight, every frame.")
    ],
    scheme: Annotated[
        str, typer.Option(help="Weight scheme: iwr, vf-mask, soft or awr (the paper's Table V).")
    ],
    out: Annotated[
        Path,
        typer.Option(help="Sidecar parquet to write; its summary goes to FILE.summary.json."),
    ],
    dataset_index: DatasetIndex = None,
    takeover_weight: Annotated[
        float, typer.Option(help="Weight of human-takeover frames, every scheme.")
    ] = 9.0,
    v_bin_threshold: Annotated[
        float,
        typer.Option(help="vf-mask: weight 0 where V_bin is below this (p_fail above 1 - it)."),
    ] = 0.5,
    soft_floor: Annotated[
        float, typer.Option(help="soft: weight = floor + (1 - floor) V_bin.")
    ] = 0.1,
    horizon_s: Annotated[
        float,
        typer.Option(
            help="awr: advantage look-ahead H_A in seconds, turned into frames at the "
            "dataset's fps (the paper: 50 frames at 30 fps)."
        ),
    ] = 50 / 30,  # vfjax.weights.PAPER_HORIZON_S (numpy is not imported here)
    horizon: Annotated[
        int | None,
        typer.Option(help="awr: H_A in dataset frames instead (overrides --horizon-s)."),
    ] = None,
    awr_beta: Annotated[
        float, typer.Option(help="awr: temperature beta_awr of exp(A / beta_awr).")
    ] = 0.3,
    w_min: Annotated[float, typer.Option(help="awr: lower clip of the weight.")] = 0.1,
    w_max: Annotated[float, typer.Option(help="awr: upper clip of the weight.")] = 9.0,
    all_episodes: Annotated[
        bool,
        typer.Option(
            help="Apply the critic weight to autonomous frames of every episode, not only of "
            "takeover episodes (the paper leaves takeover-free episodes at 1)."
        ),
    ] = False,
    fill: Annotated[
        bool,
        typer.Option(
            help="Give dataset episodes the predictions lack the critic-free IWR weight "
            "(1, or the takeover weight on takeover frames) instead of failing."
        ),
    ] = False,
    plot_episode: Annotated[
        int | None,
        typer.Option(help="Also draw the schemes on this episode_index (FILE.episode_E.png)."),
    ] = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing sidecar.")] = False,
) -> None:
    """Write per-frame training weights for every frame of DATASET, keyed like LeRobot's frame
    tables (index, episode_index, frame_index), with v_mc, p_fail, advantage and weight.

    Example (the paper's AWR weights; join the sidecar on `index`, docs/weights.md):

        vf weights runs/main --dataset DATASET --scheme awr --out weights.parquet
    """
    options = locals()  # the parameters, before any other name is bound
    from dataclasses import fields

    from vfjax import sidecar as S
    from vfjax.formats import predictions as P
    from vfjax.formats.errors import VfError
    from vfjax.weights import WeightParams, WeightsError, format_summary, plot_schemes

    try:
        params = WeightParams(**{f.name: options[f.name] for f in fields(WeightParams)})
    except WeightsError as e:
        _fail(f"--{str(e).replace('_', '-')}")
    if out.suffix != ".parquet":
        _fail(f"--out {out}: the sidecar is a parquet file; name it FILE.parquet")
    summary_file = P.summary_path(out)
    for path in (out, summary_file):
        if path.exists() and not force:
            _fail(f"{path} exists; pass --force to overwrite it")
    predictions, run_dir, frames, dataset_index, joined = _join(run, dataset, dataset_index)
    try:
        sidecar = S.build_sidecar(joined, params, fill=fill)
    except VfError as e:
        _fail(str(e))
    sidecar.summary["predictions"] = str(predictions)
    sidecar.summary["dataset"] = str(dataset)
    sidecar.summary["dataset_index"] = int(dataset_index)
    if frames["takeover_key"] is None:
        from vfjax.formats.lerobot import TAKEOVER_KEYS

        typer.secho(
            f"warning: dataset {dataset} has no takeover flag ({' / '.join(TAKEOVER_KEYS)}): "
            "every episode is takeover-free and every weight is 1",
            fg=typer.colors.YELLOW,
            err=True,
        )
    png = None
    if plot_episode is not None:
        sel = frames["episode_index"] == plot_episode
        if not sel.any():
            _fail(f"--plot-episode {plot_episode}: dataset {dataset} has no such episode_index")
        if not joined.covered[sel].all():
            _fail(f"--plot-episode {plot_episode}: the predictions lack this episode")
        png = out.with_name(f"{out.stem}.episode_{plot_episode}.png")
        if png.exists() and not force:
            _fail(f"{png} exists; pass --force to overwrite it")
        plot_schemes(
            png,
            frames["takeover"][sel],
            joined.v_mc[sel],
            joined.v_bin[sel],
            params,
            fps=float(frames["fps"]),
            title=f"{dataset.name} episode {plot_episode}: per-frame weights (shaded: takeover)",
        )
    sidecar.write(out)
    typer.echo(format_summary(sidecar.summary))
    typer.echo(f"wrote {out} ({len(sidecar.columns['index'])} frames) and {summary_file}")
    if png is not None:
        typer.echo(f"wrote {png}")


def progress(
    run: RunArg,
    dataset: Annotated[
        Path, typer.Option(help="The LeRobot dataset (v2.0, v2.1, v3.0): every frame gets one.")
    ],
    out: Annotated[
        Path,
        typer.Option(
            help="Progress parquet to write (lerobot-train reads it with "
            "--rabc_progress_path; the usual place: DATASET/valueformer_progress.parquet)."
        ),
    ],
    dataset_index: DatasetIndex = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
) -> None:
    """Write the critic's V_mc at every frame as the progress file LeRobot's RA-BC reads
    (lerobot-train --use_rabc=true), the model's provenance in its metadata.

    Columns index, episode_index, frame_index, progress_sparse (the causal hold: what the live
    critic said at the frame) and progress_dense (linear between its answers); docs/weights.md
    sets it beside the paper's four schemes. Example:

        vf progress runs/main --dataset DATASET --out DATASET/valueformer_progress.parquet
    """
    from vfjax import sidecar as S
    from vfjax.formats import predictions as P

    if out.suffix != ".parquet":
        _fail(f"--out {out}: the progress file is a parquet file; name it FILE.parquet")
    if out.exists() and not force:
        _fail(f"{out} exists; pass --force to overwrite it")
    predictions, run_dir, frames, dataset_index, joined = _join(run, dataset, dataset_index)
    provenance = {
        "format": P.PROGRESS_FORMAT,
        "format_version": P.PROGRESS_VERSION,
        "what": "ValueFormer V_mc (0 to 1, stage-aware progress) at every frame",
        "columns": {
            "progress_sparse": "the last answer at or before the frame (causal, as live)",
            "progress_dense": "linear between the answers before and after the frame",
        },
        "predictions": str(predictions),
        "dataset": str(dataset),
        "dataset_index": int(dataset_index),
        "fps": frames.get("fps"),
        "episodes_without_predictions": joined.missing,
    }
    from vfjax.rundir import CONFIG_FILE, load_run

    if run_dir is not None and (run_dir / CONFIG_FILE).is_file():  # a run, not bare predictions
        info = load_run(run_dir, need_checkpoint=False)
        provenance |= {"run": info.run_dir.name, "config": info.cfg.name, "task": info.task}
        provenance["encoder"] = info.encoder
    # LeRobot's own scoring scripts read the model's path from this key (SARM's
    # compute_rabc_weights.py: `reward_model_path` in the parquet's schema metadata)
    model = run_dir if run_dir is not None and (run_dir / CONFIG_FILE).is_file() else predictions
    provenance["reward_model_path"] = str(Path(model).resolve())
    P.write_progress(S.build_progress(joined), provenance, out)
    covered = int(joined.covered.sum())
    typer.echo(
        f"wrote {out}: {len(frames['index'])} frames, {covered} with the critic's progress"
        + (f", {len(joined.missing)} episode(s) without (NaN)" if joined.missing else "")
    )
    for line in rabc_hint(out):
        typer.echo(line)
