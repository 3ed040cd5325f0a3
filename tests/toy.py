"""A small corpus whose features carry the task's progress, so a model can learn the labels."""

import numpy as np

from vfjax.annotations import EpisodeAnnotation
from vfjax.data import Corpus, EpisodeRecord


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
