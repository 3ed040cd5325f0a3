"""`vf export`, `vf serve` and `vf replay`: the critic beside the robot (typer signatures only here).

`vf export` is JAX-side (it runs on an install without torch); `vf serve` and `vf replay` import
torch, transformers and lerobot inside the command. `vf push` and the Hub cache that `vf serve`
reads are `vfjax.cli.hub`. docs/serving.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.encoder import FAMILY_NAMES, SIZE_NAMES, Bf16, Device, EncoderWeights, Tf32, offline
from vfjax.cli.errors import ArgumentError, check
from vfjax.formats.auth import API_KEY_ENV, env_key

REMOTE_RATE_HZ = 20.0  # a policy queries the critic at about 2 Hz; replays may go faster


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address or name (only this machine can connect)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def export(
    run: Annotated[
        Path, typer.Argument(help="A run directory written by `vf train` or `vf sweep`.")
    ],
    out: Annotated[
        Path, typer.Option(help="Directory to write model.safetensors and config.json.")
    ],
    member: Annotated[
        int, typer.Option(help="Which member of a multi-member run to export (0-based).")
    ] = 0,
    ensemble: Annotated[
        bool,
        typer.Option(help="Export every member; the server averages their probabilities."),
    ] = False,
    force: Annotated[bool, typer.Option(help="Overwrite an existing export in --out.")] = False,
    dataset: Annotated[
        list[str] | None,
        typer.Option(
            help="The Hub id (ORG/NAME) of a training dataset, for the model card; repeat for "
            "each (default: the store's datasets kept in lerobot's Hub layout)."
        ),
    ] = None,
) -> None:
    """Write the run's best checkpoint as a Hub model repository: weights, config and card.

    The files: model.safetensors (the PyTorch twin's), config.json (what `vf serve` reads),
    README.md (the model card, with `vf eval`'s metrics when RUN/eval/metrics.json exists) and
    training_config.json. The frozen encoder is named and checked by sha256, never copied.
    Example:

        vf export runs/main --out critic/
    """
    from vfjax.export import export_run

    config = export_run(run, out, member=member, ensemble=ensemble, force=force, datasets=dataset)
    if config["time_features"] == "paper":
        typer.secho(
            "warning: this critic uses the paper's time features (the fraction of the episode "
            "elapsed), which need each episode's length; live, the server substitutes the "
            "client's episode_duration_s, --duration-s or the model's nominal horizon. For a "
            "critic meant to run live, train with --config paper-live "
            "(or --set model.time_features=horizon).",
            fg="yellow",
            err=True,
        )
    alert = config["alert"]
    typer.echo(
        f"wrote {out}: {config['n_tensors']} tensors, member(s) {config['members']}; "
        f"alert threshold {alert['threshold']:g} ({alert['threshold_source']}); "
        f"encoder: {config['encoder_provenance']}"
    )


def serve(
    export_dir: Annotated[
        str,
        typer.Argument(
            help="A directory written by `vf export`, or a Hub model repo (ORG/NAME[@REVISION]) "
            "already in the local Hugging Face cache (never downloaded)."
        ),
    ],
    encoder: Annotated[
        str | None,
        typer.Option(
            help=f"The frozen encoder: {' or '.join(FAMILY_NAMES)} (default: the one the store "
            "records; another is refused)."
        ),
    ] = None,
    encoder_size: Annotated[
        str | None,
        typer.Option(help=f"DINOv3 size: {SIZE_NAMES} (default: the one the store records)."),
    ] = None,
    encoder_weights: EncoderWeights = None,
    host: Annotated[
        str,
        typer.Option(help="Address to listen on; one other than loopback needs --allow-remote."),
    ] = "127.0.0.1",
    allow_remote: Annotated[
        bool,
        typer.Option(
            help="Listen on a non-loopback address; then clients must send the API key "
            f"(--api-key or ${API_KEY_ENV})."
        ),
    ] = False,
    api_key: Annotated[
        str | None,
        typer.Option(
            help="Clients must send `Authorization: Api-Key KEY` (openpi's way; default: "
            f"${API_KEY_ENV} if set)."
        ),
    ] = None,
    port: Annotated[
        int, typer.Option(help="Port of the websocket, GET /healthz and the monitor page /monitor.")
    ] = 8765,
    p_fail_threshold: Annotated[
        float | None,
        typer.Option(help="p_fail alert threshold (default: the export's, from evaluation)."),
    ] = None,
    threshold_rule: Annotated[
        str,
        typer.Option(
            help="Which recorded threshold: export (the matched-FPR one, or 0.5 by default) or "
            "conformal."
        ),
    ] = "export",
    sustain: Annotated[
        int | None,
        typer.Option(
            help="Ticks in a row at or above the threshold before `alert` is set (default: the "
            "export's, the rule its evaluation measured false alarms and leads with)."
        ),
    ] = None,
    duration_s: Annotated[
        float | None,
        typer.Option(
            help="Nominal episode length for time_features=paper when a client sends none "
            "(default: the model's nominal_horizon_s)."
        ),
    ] = None,
    bf16: Bf16 = False,
    tf32: Tf32 = True,
    device: Device = None,
    max_message_mb: Annotated[
        float, typer.Option(help="Requests larger than this get an error reply.")
    ] = 32.0,
    max_sessions: Annotated[int, typer.Option(help="Sessions served at once.")] = 32,
    max_rate_hz: Annotated[
        float,
        typer.Option(
            help="Requests per second one connection may send (0: no limit; with "
            f"--allow-remote the default is {REMOTE_RATE_HZ:g})."
        ),
    ] = 0.0,
    allow_other_encoder: Annotated[
        bool,
        typer.Option(help="Serve with weights other than those the feature store was made with."),
    ] = False,
    reuse_port: Annotated[
        bool,
        typer.Option(
            help="Share --port with other `vf serve --reuse-port` processes (SO_REUSEPORT): the "
            "kernel gives each new session to one of them, and it stays there (docs/serving.md)."
        ),
    ] = False,
    allow_origin: Annotated[
        list[str] | None,
        typer.Option(
            help="A web origin (scheme://host:port) whose pages may open critic sessions; "
            "repeat for more. Default none: a session from a browser page is refused (policy "
            "clients send no Origin), so no other site's page can use the critic."
        ),
    ] = None,
) -> None:
    """Serve the critic over a websocket: per-session windows, V_mc, p_fail and the alert.

    EXPORT is a directory, or a repo pushed with `vf push` and fetched with `hf download
    ORG/NAME` into the Hugging Face cache ($HF_HUB_CACHE). --encoder-weights may be left out
    for an export whose store was made with a random-initialised encoder or with the
    efficientnet-lite0 weights installed with the package. Example:

        vf serve critic/ --encoder-weights DINOV3_DIR --port 8765
    """
    check(
        p_fail_threshold is None or 0.0 < p_fail_threshold < 1.0,
        f"--p-fail-threshold must be in (0, 1), got {p_fail_threshold}",
    )
    check(
        threshold_rule in ("export", "conformal"),
        f"--threshold-rule must be export or conformal, got {threshold_rule!r}",
    )
    check(duration_s is None or duration_s > 0, f"--duration-s must be > 0, got {duration_s}")
    check(sustain is None or sustain >= 1, f"--sustain must be >= 1, got {sustain}")
    check(
        max_message_mb > 0 and max_sessions >= 1,
        "--max-message-mb must be > 0 and --max-sessions >= 1",
    )
    check(max_rate_hz >= 0, f"--max-rate-hz must be >= 0, got {max_rate_hz}")
    for origin in allow_origin or ():
        from urllib.parse import urlsplit

        parts = urlsplit(origin.strip())
        check(
            parts.scheme in ("http", "https") and parts.netloc and parts.path in ("", "/")
            and not parts.query,
            f"--allow-origin {origin!r} is not a web origin: give scheme://host[:port], "
            "as the page's address starts (e.g. http://localhost:3000)",
        )  # fmt: skip
    api_key = api_key or env_key()
    check(
        is_loopback(host) or allow_remote,
        f"--host {host} would accept connections from other machines: pass --allow-remote "
        f"(with --api-key or ${API_KEY_ENV}), or listen on 127.0.0.1",
    )
    check(
        not allow_remote or api_key,
        f"--allow-remote needs an API key: pass --api-key KEY or set ${API_KEY_ENV}",
    )
    if allow_remote and not max_rate_hz:
        max_rate_hz = REMOTE_RATE_HZ
    offline()
    from vfjax.cli.hub import resolve_export

    export_dir = resolve_export(export_dir)
    import asyncio
    import logging

    from features.encoders import pick_device
    from features.serve import (
        Critic,
        CriticServer,
        ServeOptions,
        Session,
        build_encoder,
        usable_host,
    )
    from vfjax.formats.export import load_export_config

    check(
        encoder is None or encoder in FAMILY_NAMES,
        f"--encoder must be {' or '.join(FAMILY_NAMES)}, got {encoder!r}",
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    config = load_export_config(export_dir)
    enc = build_encoder(
        config,
        encoder_weights,
        encoder_size,
        pick_device(device),
        bf16=bf16,
        tf32=tf32,
        allow_other_encoder=allow_other_encoder,
        name=encoder,
    )
    options = ServeOptions(
        threshold=p_fail_threshold,
        threshold_rule=threshold_rule,
        sustain=sustain,
        duration_s=duration_s,
        max_message_bytes=int(max_message_mb * (1 << 20)),
        max_sessions=max_sessions,
        max_rate_hz=max_rate_hz,
    )
    critic = Critic(export_dir, enc, options)
    server = CriticServer(
        critic, host, port, api_key=api_key, reuse_port=reuse_port,
        allow_origins=tuple(allow_origin or ()),
    )  # fmt: skip
    meta = critic.metadata(Session(0, critic.seq_len))
    # An address a browser can open (not 0.0.0.0; IPv6 in brackets). The key is not printed:
    # the log is no place for it; in the address it goes percent-encoded
    # (urllib.parse.quote(KEY, safe="")), as `+` and `/` of a base64 key would be misread.
    web = f"http://{usable_host(host)}:{port}"
    monitor = f"{web}/monitor" + ("?token=KEY (KEY percent-encoded)" if api_key else "")
    typer.echo(
        f"serving {export_dir} on ws://{usable_host(host)}:{port}"
        f"{' (all interfaces)' if host.strip('[]') in ('0.0.0.0', '::', '') else ''} "
        f"(health: {web}/healthz)\n"
        f"  monitor page: {monitor}\n"
        f"  cameras {', '.join(meta['cameras'])}; state {meta['state_dim']}; window "
        f"{meta['seq_len']} x {meta['stride_s']} s; {meta['members']} member(s)\n"
        f"  encoder {meta['encoder']} on {meta['device']}\n"
        f"  alert at p_fail >= {meta['threshold']:g} ({meta['threshold_source']})\n"
        f"  time features: {meta['time_note']}",
        err=True,
    )
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        pass
    except OSError as e:
        raise ArgumentError(f"cannot listen on {host}:{port} ({e})") from e


def replay(
    dataset: Annotated[Path, typer.Argument(help="A local LeRobot dataset (v2.0, v2.1, v3.0).")],
    episode: Annotated[int, typer.Option(help="Episode index to stream.")],
    out: Annotated[Path, typer.Option(help="Directory for answers.parquet and monitor.png.")],
    server: Annotated[str, typer.Option(help="The critic server's websocket URL.")] = (
        "ws://localhost:8765"
    ),
    speed: Annotated[
        float,
        typer.Option(help="Playback speed: 1 streams at the recorded rate; 0 as fast as answered."),
    ] = 1.0,
    send_duration: Annotated[
        bool,
        typer.Option(
            help="Send the episode's recorded length as episode_duration_s (what offline "
            "evaluation uses; a live robot cannot)."
        ),
    ] = True,
    force: Annotated[
        bool, typer.Option(help="Overwrite existing files in --out (and the --rrd file).")
    ] = False,
    rrd: Annotated[
        Path | None,
        typer.Option(
            help="Also write the episode as a rerun recording (.rrd): the cameras, V_mc, p_fail, "
            "its threshold and the alerts on the episode's timeline; open it with `rerun FILE`."
        ),
    ] = None,
) -> None:
    """Stream a recorded episode through a running critic server as a policy client would.

    Example (as fast as the server answers, with a rerun recording):

        vf replay DATASET --episode 3 --out replay/ --speed 0 --rrd replay/episode_3.rrd
    """
    check(speed >= 0, f"--speed must be >= 0, got {speed}")
    offline()
    from features.replay import replay as run_replay

    result = run_replay(
        dataset, episode, server, out, speed=speed, send_duration=send_duration, force=force,
        rrd=rrd,
    )  # fmt: skip
    typer.echo("\n".join(result.lines))
