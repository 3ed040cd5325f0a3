"""`vf extract` and `vf views`: the feature-store commands (typer signatures only at top level).

torch, transformers and lerobot are imported inside the commands, so `vf --help` stays fast and
works on a JAX-only install.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.encoder import (
    FAMILY_NAMES,
    Bf16,
    Device,
    EncoderSize,
    EncoderWeights,
    Tf32,
    offline,
)
from vfjax.cli.errors import check

views_app = typer.Typer(
    help="Views: the cameras and ROI crop boxes that become CLS tokens.", no_args_is_help=True
)


def extract(
    datasets: Annotated[
        list[str],
        typer.Argument(
            help="Local LeRobot dataset roots (v2.0, v2.1, v3.0), each optionally tagged "
            "PATH=expert, PATH=rollout or PATH=hil (untagged: expert): the source of the "
            "episodes the dataset itself does not record (see --source-from).",
            show_default=False,
        ),
    ],
    out: Annotated[
        str,
        typer.Option(
            help="The store to write: a directory, or a URL tensorstore writes (gs://..., s3://...)."
        ),
    ],
    views: Annotated[
        Path | None,
        typer.Option(help="Views file (TOML); default: the six ALOHA views (`vf views show`)."),
    ] = None,
    encoder: Annotated[
        str,
        typer.Option(
            help=f"The frozen encoder: {' or '.join(FAMILY_NAMES)} (Google's ImageNet-1k "
            "EfficientNet-Lite0, whose weights install with the package; docs/feature_store.md)."
        ),
    ] = FAMILY_NAMES[0],
    encoder_weights: EncoderWeights = None,
    random_init: Annotated[
        bool,
        typer.Option(
            help="Use a random-initialised encoder instead of weights (tests, demos, speed); the store says so."
        ),
    ] = False,
    seed: Annotated[int, typer.Option(help="Seed of the random-initialised encoder.")] = 0,
    encoder_size: EncoderSize = None,
    resolution: Annotated[
        int | None,
        typer.Option(
            help="Input size in px. DINOv3: a multiple of 16, default 512 (the paper's 518 is 512 "
            "exactly for patch 16); efficientnet-lite0: a multiple of 32, default 224."
        ),
    ] = None,
    stride_s: Annotated[
        float,
        typer.Option(help="Seconds between samples (the paper: 0.5, every 15th frame at 30 fps)."),
    ] = 0.5,
    batch_size: Annotated[
        int, typer.Option(help="Samples per forward pass; each contributes one image per view.")
    ] = 16,
    bf16: Bf16 = False,
    tf32: Tf32 = False,
    device: Device = None,
    features_dtype: Annotated[
        str, typer.Option(help="Storage dtype of the features: float16 or float32.")
    ] = "float16",
    skip_bad_episodes: Annotated[
        bool,
        typer.Option(
            help="Skip episodes with bad or missing videos or frames, and list them in the report."
        ),
    ] = False,
    source_from: Annotated[
        str,
        typer.Option(
            help="Where each episode's source (expert, rollout, hil: the sampler's groups) comes "
            "from: `dataset`, the dataset's own annotations/episodes.csv (vf sim writes one) "
            "where it lists the episode, else the PATH=SOURCE tag; `tag`, the tag for every "
            "episode."
        ),
    ] = "dataset",
    force: Annotated[
        bool, typer.Option(help="Overwrite a complete store, or restart an unfinished one.")
    ] = False,
    decode_ahead: Annotated[
        int,
        typer.Option(
            help="Episodes decoded ahead of the encoder, in a thread (0: decode in line; "
            "docs/benchmarks.md measures both on a CPU). Not with --ray: each actor decodes "
            "its episode, then encodes it."
        ),
    ] = 1,
    ray: Annotated[
        str | None,
        typer.Option(
            help="Decode and encode on a Ray cluster (docs/feature_store.md): `local` starts one "
            "on this machine; else its address (`auto`, HOST:PORT, ray://HOST:10001). The "
            "datasets and --out must be paths every node sees."
        ),
    ] = None,
    ray_workers: Annotated[
        int, typer.Option(help="Ray actors, each holding the encoder once (with --ray).")
    ] = 2,
    ray_cpus: Annotated[
        float, typer.Option(help="CPUs per Ray actor, also its torch threads (with --ray).")
    ] = 1.0,
    ray_gpus: Annotated[float, typer.Option(help="GPUs per Ray actor (with --ray).")] = 0.0,
) -> None:
    """Encode every stride_s-th second of each episode through a frozen encoder into a feature store.

    An interrupted run resumes where it stopped when run again with the same arguments.
    Example (a rollout dataset and an expert one, six views of DINOv3 ViT-L/16; without DINOv3
    weights, `--encoder efficientnet-lite0` needs none):

        vf extract ROLLOUTS=rollout DEMOS=expert --views views.toml --encoder-weights DINOV3_DIR --out STORE
    """
    check(
        encoder in FAMILY_NAMES, f"--encoder must be {' or '.join(FAMILY_NAMES)}, got {encoder!r}"
    )
    check(
        encoder != "dinov3" or encoder_weights is not None or random_init,
        "no encoder weights: pass --encoder-weights (a DINOv3 Hugging Face folder or Meta's "
        ".pth), --encoder efficientnet-lite0 for the pretrained encoder that installs with the "
        "package, or --random-init for a random-initialised encoder (features then carry no "
        "meaning)",
    )
    check(
        encoder_weights is None or not random_init,
        "--encoder-weights and --random-init are exclusive",
    )
    check(decode_ahead >= 0, f"--decode-ahead must be >= 0, got {decode_ahead}")
    check(
        source_from in ("dataset", "tag"),
        f"--source-from must be dataset or tag, got {source_from!r}",
    )
    check(ray_workers >= 1, f"--ray-workers must be >= 1, got {ray_workers}")
    check(ray_cpus > 0 and ray_gpus >= 0, "--ray-cpus must be > 0 and --ray-gpus >= 0")
    offline()
    from features.encoders import family
    from features.extract import DatasetSpec, Options, plan
    from features.extract import extract as run_extract
    from features.views import load_views

    fam = family(encoder)
    check(
        encoder_size is None or encoder_size in fam.sizes,
        f"--encoder-size must be one of {', '.join(fam.sizes)}, got {encoder_size!r}"
        if fam.sizes
        else f"--encoder-size: {encoder} has one size only (leave it out)",
    )
    resolution = resolution or fam.default_resolution
    fam.check_resolution(resolution)
    check(
        encoder_weights is None or encoder_weights.expanduser().exists(),
        f"encoder weights {encoder_weights}: no such file or folder",
    )
    specs = [DatasetSpec.parse(d) for d in datasets]
    options = Options(
        stride_s=stride_s,
        batch_size=batch_size,
        features_dtype=features_dtype,
        skip_bad_episodes=skip_bad_episodes,
        force=force,
        prefetch=decode_ahead,
        source_from=source_from,
    )
    view_set = load_views(views)
    # Every dataset and episode is checked before the encoder's weights are read (seconds to
    # minutes for ViT-L), so bad input is refused at once and nothing is written.
    planned = plan(specs, view_set, options)
    make_encoder = functools.partial(
        build_encoder, encoder, encoder_weights, encoder_size, random_init, seed, view_set,
        resolution, device, bf16, tf32,
    )  # fmt: skip
    encoder = make_encoder()
    encoded = None
    if ray is not None:
        from features.extract_ray import RayOptions, connect, ray_encoded

        ray_options = RayOptions(
            address=None if ray == "local" else ray,
            workers=ray_workers,
            cpus_per_worker=ray_cpus,
            gpus_per_worker=ray_gpus,
        )
        resources = connect(ray_options)
        typer.echo(
            f"ray: {ray_workers} actor(s) of {ray_cpus:g} CPU / {ray_gpus:g} GPU on a cluster of "
            f"{resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs",
            err=True,
        )
        encoded = ray_encoded(make_encoder, ray_options)
    report = run_extract(out, specs, view_set, encoder, options, planned, encoded)
    typer.echo("\n".join(report.lines))


def build_encoder(
    name, weights, size, random_init, seed, view_set, resolution, device, bf16, tf32
):  # fmt: skip
    """The extraction's encoder; a Ray actor builds its own with the same arguments."""
    from features.encoders import ViewEncoder, load_encoder, pick_device

    model, info = load_encoder(name, weights, size=size, random_init=random_init, seed=seed)
    return ViewEncoder(model, info, view_set, resolution, pick_device(device), bf16=bf16, tf32=tf32)


@views_app.command("init")
def views_init(
    dataset: Annotated[
        Path, typer.Argument(help="A local LeRobot dataset root.", show_default=False)
    ],
    out: Annotated[Path, typer.Option(help="Views file (TOML) to write.")],
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
) -> None:
    """Start a views file from the dataset's own cameras: each whole, and an ROI box of each to
    edit (check the boxes with `vf views draw`).

    The paper's six views are three cameras and a gripper ROI in each; a box is [left, top,
    right, bottom] in fractions of the image. Example:

        vf views init DATASET --out views.toml && vf views draw DATASET --views views.toml --out boxes.png
    """
    from features.views import views_for_cameras
    from vfjax.formats import atomic
    from vfjax.formats.lerobot import DatasetError, open_dataset, resolve_dataset

    check(force or not out.exists(), f"{out} exists; pass --force to overwrite it")
    dataset = resolve_dataset(dataset)  # a repo id: LeRobot's local cache
    ds = open_dataset(dataset)
    if not ds.video_keys:
        raise DatasetError(ds.root, "no video cameras in meta/info.json (only video is read)")
    view_set = views_for_cameras(ds.video_keys, source=f"the cameras of {ds.root.name}")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out, view_set.to_toml())
    typer.echo(
        f"wrote {out}: {len(view_set.views)} views of {len(ds.video_keys)} camera(s) "
        f"({', '.join(ds.video_keys)}); move the ROI boxes, then check them with "
        f"vf views draw {dataset} --views {out} --out boxes.png"
    )


@views_app.command("show")
def views_show(
    views: Annotated[
        Path | None, typer.Option(help="Views file (TOML); default: the six ALOHA views.")
    ] = None,
) -> None:
    """Print a views file (the default ALOHA layout unless --views): a start for your own.

    Example:

        vf views show > views.toml
    """
    from features.views import load_views

    typer.echo(load_views(views).to_toml(), nl=False)


@views_app.command("draw")
def views_draw(
    dataset: Annotated[
        Path, typer.Argument(help="A local LeRobot dataset root.", show_default=False)
    ],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    views: Annotated[
        Path | None, typer.Option(help="Views file (TOML); default: the six ALOHA views.")
    ] = None,
    episode: Annotated[int, typer.Option(help="Episode index to take the frame from.")] = 0,
    time_s: Annotated[
        float, typer.Option(help="Time in the episode, in seconds, of the frame.")
    ] = 0.0,
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
) -> None:
    """Draw every view's crop box on a frame of each camera, so you can set the boxes.

    Example (the frame 5 s into episode 0):

        vf views draw DATASET --views views.toml --time-s 5 --out boxes.png
    """
    check(force or not out.exists(), f"{out} exists; pass --force to overwrite it")
    offline()
    import numpy as np

    from features.video import VideoMismatch, decode_episode
    from features.views import draw_views, load_views
    from vfjax.formats.lerobot import (
        TOLERANCE_S,
        DatasetError,
        FrameTables,
        open_dataset,
        resolve_dataset,
    )

    view_set = load_views(views)
    dataset = resolve_dataset(dataset)  # a repo id: LeRobot's local cache
    ds = open_dataset(dataset)
    ds.check_cameras(view_set.cameras)
    refs = {e.episode_index: e for e in ds.episodes}
    if episode not in refs:
        raise DatasetError(ds.root, f"no episode {episode} (it has {len(refs)})", episode)
    ref = refs[episode]
    ts = FrameTables(ds).read(ref)["timestamp"]
    keep = np.array([int(np.argmin(np.abs(ts - time_s)))])
    frames = {}
    for camera in view_set.cameras:
        if camera not in ref.videos:
            raise DatasetError(ds.root, "no video of this camera", episode, camera)
        try:
            frames[camera] = decode_episode(ref.videos[camera], ts, keep, ds.fps, TOLERANCE_S)[0]
        except VideoMismatch as e:
            raise DatasetError(ds.root, str(e), episode, camera) from None
    draw_views(frames, view_set, out)
    typer.echo(f"wrote {out} ({len(view_set.views)} views over {len(view_set.cameras)} cameras)")
