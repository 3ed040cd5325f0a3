"""A small corpus whose features carry the task's progress, so a model can learn the labels."""

import numpy as np

from vfjax.data import Corpus, EpisodeRecord
from vfjax.formats.annotations import EpisodeAnnotation


def toy_corpus(n_episodes=24, n_views=2, view_dim=32, state_dim=14, n_stages=4, seed=0):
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
