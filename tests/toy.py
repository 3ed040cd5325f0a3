"""A small corpus whose features carry the task's progress, so a model can learn the labels;
and the helpers several test modules share (one of each: `vf` in this process, a free port, the
test-size extraction settings, a critic's predictions, a run's offline values).

Nothing heavy is imported at the top: a module that takes only `free_port` or `run` from here
does not import jax.
"""

import json

import numpy as np


def toy_corpus(n_episodes=24, n_views=2, view_dim=32, state_dim=14, n_stages=4, seed=0):
    from vfjax.data import Corpus, EpisodeRecord
    from vfjax.formats.annotations import EpisodeAnnotation

    rng = np.random.default_rng(seed)
    proj = rng.normal(size=(4, n_views * view_dim)) / 2
    feats, states, times, flags, records, anns = [], [], [], [], [], {}
    row = 0
    for e in range(n_episodes):
        n = int(rng.integers(24, 40))
        k = np.arange(n)
        kind = e % 4  # 0, 1: success; 2: failure; 3: success with a takeover
        progress = k / (n - 1)
        broken = np.zeros(n)
        ann = EpisodeAnnotation(episode=e, outcome="success")
        if kind == 2:
            done = int(rng.integers(1, n_stages))
            k_fail = done * n // n_stages
            progress = np.minimum(progress, k_fail / (n - 1))
            broken = (k > k_fail).astype(float)
            ann = EpisodeAnnotation(
                episode=e, outcome="failure", stages_done=done, t_fail=float(k_fail * 0.5)
            )
        flag = np.zeros(n, bool)
        if kind == 3:
            flag[n // 2 : n // 2 + 4] = True
            broken = flag.astype(float)
        basis = np.stack([np.sin(3 * progress), np.cos(3 * progress), progress, broken], axis=1)
        feats.append(basis @ proj + 0.05 * rng.normal(size=(n, n_views * view_dim)))
        states.append(
            np.repeat(progress[:, None], state_dim, axis=1) + 0.01 * rng.normal(size=(n, state_dim))
        )
        times.append(k * 0.5)
        flags.append(flag)
        source = "expert" if kind == 0 else "rollout"
        records.append(EpisodeRecord(e, source, row, n, n * 0.5))
        anns[e] = ann
        row += n
    corpus = Corpus(
        features=np.concatenate(feats).astype(np.float32),
        state=np.concatenate(states).astype(np.float32),
        timestamp=np.concatenate(times).astype(np.float32),
        takeover=np.concatenate(flags),
        episodes=tuple(records),
    )
    return corpus, anns


def toy_store(url, corpus, *, fps=30.0, stride_s=0.5, encoder=None):
    """Write `corpus` as a real feature store (features.store_writer: tensorstore, no torch)."""
    from features.store_writer import ArrayDef, StoreWriter
    from vfjax.formats import store as S

    n_views = 2
    width = corpus.features.shape[1]
    arrays = {
        "features": ArrayDef("float32", width, 64),
        "state": ArrayDef("float32", corpus.state.shape[1], 256),
        "episode": ArrayDef("int32", None, 256),
        "index": ArrayDef("int64", None, 256),
        "frame_index": ArrayDef("int32", None, 256),
        "timestamp": ArrayDef("float32", None, 256),
        "time_frac": ArrayDef("float32", None, 256),
        "intervention": ArrayDef("uint8", None, 256),
    }
    plan = {
        "format": S.FORMAT,
        "format_version": S.FORMAT_VERSION,
        "stride_s": stride_s,
        "features_dtype": "float32",
        "n_views": n_views,
        "view_dim": width // n_views,
        "views": [{"name": f"v{i}", "camera": f"observation.images.v{i}"} for i in range(2)],
        "state_key": "observation.state",
        "state_dim": corpus.state.shape[1],
        "sources": [{"root": str(url) + "-dataset", "source": "rollout", "episodes": None}],
        "encoder": encoder
        or {"name": "toy", "resolution": 32, "compute_dtype": "float32", "random_init": True,
            "seed": 0},
    }  # fmt: skip
    w = StoreWriter(str(url), plan, arrays, len(corpus.features), False)
    step = round(stride_s * fps)
    index0 = 0
    for ordinal, ep in enumerate(corpus.episodes):
        sl = slice(ep.first_row, ep.first_row + ep.n_rows)
        t = corpus.timestamp[sl]
        frames = np.arange(ep.n_rows) * step
        w.write_episode(
            ordinal,
            {
                "features": corpus.features[sl],
                "state": corpus.state[sl],
                "episode": np.full(ep.n_rows, ordinal, np.int32),
                "index": index0 + frames,
                "frame_index": frames.astype(np.int32),
                "timestamp": t,
                "time_frac": t / max(t[-1], 1e-6),
                "intervention": corpus.takeover[sl].astype(np.uint8),
            },
            {
                "dataset": 0, "episode_index": ep.episode, "source": ep.source,
                "n_frames": int(frames[-1]) + 1, "fps": fps, "duration_s": ep.duration_s,
                "task": "toy", "outcome": None, "has_intervention": True,
            },
        )  # fmt: skip
        index0 += int(frames[-1]) + 1
    w.finalize()
    return S.open_store(str(url))


def toy_annotations(directory, corpus, anns, task="sandwich"):
    """Write `anns` (episode -> EpisodeAnnotation) as the annotation tables of the toy corpus's
    dataset (`vfjax.formats.annotations.write_annotations`, which checks them)."""
    from vfjax.formats.annotations import EpisodeInfo, write_annotations
    from vfjax.formats.stages import get_task

    infos = {
        r.episode: EpisodeInfo(r.episode, r.duration_s, None, r.source) for r in corpus.episodes
    }
    write_annotations(directory, anns, infos, get_task(task))
    return directory


# ------------------------------------------------------------------------ shared helpers


def free_port() -> int:
    """A TCP port of 127.0.0.1 that nothing listens on now (the kernel's pick)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(*args):
    """`vf ARGS` in this process (typer's test runner), each argument as a string."""
    from typer.testing import CliRunner

    from vfjax.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


# Two views of one camera (the ALOHA sets' and the shared G1 set's `cam_high`), the whole image
# and a region of it: the views file of the tests that extract.
VIEWS_TOML = """
[[views]]
name = "cam_high"
camera = "observation.images.cam_high"

[[views]]
name = "cam_high_roi"
camera = "observation.images.cam_high"
box = [0.3, 0.2, 0.7, 0.8]
"""
# `vf extract` at test size: a random-initialised ViT-S/16 at 32 px.
FAST = ["--random-init", "--encoder-size", "vit-s16", "--resolution", "32", "--batch-size", "8"]


# A hand-made critic's predictions over a tiny LeRobot dataset (tests/tiny_lerobot.py, 10 fps):
# an answer every CRITIC_STRIDE frames, in `vf eval`'s predictions format.
CRITIC_STRIDE = 5  # frames between critic answers: 0.5 s at the tiny dataset's 10 fps
CRITIC_LENGTHS = (20, 30, 40)  # the episodes (frames) of the dataset the weights tests score


def critic_answers(e: int, k: np.ndarray):
    """V_mc and V_bin of episode `e` at frames `k`."""
    v_mc = 0.2 + 0.01 * k + 0.1 * e
    v_bin = np.where((e == 1) & (k >= 5) & (k < 12), 0.3, 0.9)  # flags the run-up to the takeover
    return v_mc, v_bin


def write_predictions(path, lengths, takeover, skip=(), dataset: int = 0):
    """A predictions parquet as `vf eval` writes it: one row per store sample."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from vfjax.formats import predictions as F

    cols: dict[str, list] = {k: [] for k in (*F.WEIGHTS_INPUT_COLUMNS, "timestamp")}
    start = 0
    for e, n in enumerate(lengths):
        k = np.arange(0, n, CRITIC_STRIDE)
        if e not in skip:
            v_mc, v_bin = critic_answers(e, k)
            for name, values in (
                ("episode", np.full(len(k), e)),
                ("dataset", np.full(len(k), dataset)),
                ("episode_index", np.full(len(k), e)),
                ("index", start + k),
                ("frame_index", k),
                ("timestamp", k / 10),
                ("takeover", [takeover(e, int(i)) for i in k]),
                ("v_mc", v_mc),
                ("v_bin", v_bin),
            ):
                cols[name] += list(values)
        start += n
    m = len(cols["index"])
    table = pa.table(
        {
            "episode": pa.array(cols["episode"], pa.int32()),
            "dataset": pa.array(cols["dataset"], pa.int32()),
            "episode_index": pa.array(cols["episode_index"], pa.int64()),
            "index": pa.array(cols["index"], pa.int64()),
            "frame_index": pa.array(cols["frame_index"], pa.int32()),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            "source": pa.array(["hil"] * m),
            "split": pa.array(["train"] * m),
            "takeover": pa.array(cols["takeover"], pa.bool_()),
            "v_mc": pa.array(cols["v_mc"], pa.float32()),
            "p_fail": pa.array(1 - np.asarray(cols["v_bin"]), pa.float32()),
            "v_bin": pa.array(cols["v_bin"], pa.float32()),
            **{c: pa.array(np.full(m, np.nan), pa.float32()) for c in ("label_mc", "label_bin")},
            **{c: pa.array(np.ones(m), pa.float32()) for c in ("weight_mc", "mask_bin")},
        }
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def offline_values(tmp, episode):
    """V_mc and p_fail of every store row of an episode (the run `tmp/run` on the store
    `tmp/store`): window_rows + ValueFormer in JAX."""
    import jax
    import jax.numpy as jnp

    from vfjax.config import config_from_dict
    from vfjax.formats.store import open_store
    from vfjax.model import ValueFormer, inference_config, time_features
    from vfjax.run import load_best_params
    from vfjax.windows import window_rows

    cfg = config_from_dict(json.loads((tmp / "run" / "config.json").read_text()))
    params = jax.tree.map(lambda x: x[0], load_best_params(tmp / "run", cfg))
    fs = open_store(tmp / "store")
    ep = fs.episodes
    i = int(np.flatnonzero(ep["episode_index"] == episode)[0])
    first, n = int(ep["first_row"][i]), int(ep["n_rows"][i])
    rows = np.arange(first, first + n)
    win = np.asarray(window_rows(jnp.asarray(rows), jnp.full(n, first), cfg.model.seq_len))
    feats, state, ts = fs.read("features"), fs.read("state"), fs.read("timestamp")
    tfeat = np.asarray(time_features(ts, float(ep["duration_s"][i]), cfg.model))
    v_mc, v_bin = ValueFormer(inference_config(cfg.model)).apply(
        {"params": params}, feats[win], state[win], tfeat[win]
    )
    return np.asarray(jax.nn.sigmoid(v_mc)), 1 - np.asarray(jax.nn.sigmoid(v_bin)), ts[rows]


def export_encoder(export):
    """The encoder an export's config names, built as `vf serve` builds it."""
    from features.serve import build_encoder
    from vfjax.formats.export import load_export_config

    return build_encoder(load_export_config(export))


def serve_in_thread(export, encoder, api_key=None, allow_origins=(), **options):
    """A `CriticServer` of `export` on a free loopback port, in a thread of this process:
    `(server, port)`; `options` are `ServeOptions`' fields. Stop it with `server.stop()`."""
    from features.serve import Critic, CriticServer, ServeOptions

    critic = Critic(export, encoder, ServeOptions(**options))
    server = CriticServer(critic, "127.0.0.1", 0, api_key, allow_origins=allow_origins)
    return server, server.start_in_thread()
