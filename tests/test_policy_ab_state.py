"""The state-based chunk policy (features/policy_state.py): it learns a toy chunk from a real
LeRobot dataset, its per-sample weights decide what it imitates, and its temporal ensembling
is ACT's.

The toy dataset (written with lerobot's writer): in episode e the 14 joints move by v_e per
frame (state k = s0 + k v_e) and the action is the next state, so the chunk from frame k is
state_k + (j + 1) v_e, j < K; the environment state carries v_e. One more episode stands still
at episode 0's state of frame 10, action = state, for all its frames: the imitated freeze.
"""

import math

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot")

from features import policy_ab as P
from features import policy_state as S
from features.sim import scene
from features.sim.closed_loop import policy_features

FPS = 10
N = 30  # frames per episode
SPEEDS = (0.01, -0.01, 0.02, -0.02, 0.015)
F = 10  # the frame of episode 0 at which the frozen episode stands still


def _episodes():
    out = []
    for e, v in enumerate(SPEEDS):
        s0 = np.linspace(-0.5, 0.5, 14, dtype=np.float32) + 0.1 * e
        state = s0[None] + v * np.arange(N, dtype=np.float32)[:, None]
        env = np.zeros((N, 7), np.float32)
        env[:, 0] = v * 10
        env[:, 3] = 1.0
        out.append((state, env, np.concatenate([state[1:], state[-1:] + v]), False))
    state, env, _, _ = out[0]
    still = np.repeat(state[F : F + 1], N, axis=0)
    out.append((still, env, still.copy(), True))
    return out


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("toy") / "ds"
    spec = scene.get_task("transfer-cube")
    ds = LeRobotDataset.create(repo_id=P.REPO_ID, fps=FPS, features=policy_features(spec),
                               root=root, robot_type="aloha", use_videos=False)  # fmt: skip
    eps = _episodes()
    for state, env, action, _ in eps:
        for k in range(N):
            ds.add_frame({
                "observation.state": state[k], S.ENV_STATE: env[k], "action": action[k],
                "next.reward": np.zeros(1, np.float32), "next.success": np.zeros(1, bool),
                "intervention": np.zeros(1, bool), "task": spec.task_string,
            })  # fmt: skip
        ds.save_episode()
    ds.finalize()
    torch.set_num_threads(1)  # the suite runs two workers on two cores
    size = S.StateChunkSize(hidden=128, steps=800, warmup_steps=50)
    dataset, meta = S.open_dataset(root, size)
    samples = P.materialise(dataset)
    frozen = torch.tensor([f for *_, f in eps for _ in range(N)])
    return meta, samples, frozen, size


def _error(trained, samples, episode: int, frames=slice(0, N)) -> tuple[float, float]:
    """Mean |predicted - moving chunk| over the episode's unpadded chunks from `frames`, and the
    same for the prediction "hold the current state" (the frozen episode's chunk)."""
    rows = slice(episode * N + frames.start, episode * N + frames.stop)
    state, env = samples[S.STATE][rows], samples[S.ENV_STATE][rows]
    keep = ~samples["action_is_pad"][rows]
    v = SPEEDS[episode]
    want = state[:, None, :] + v * torch.arange(1, trained.model.chunk + 1)[None, :, None]
    got = S.predict_chunk(trained, state.numpy(), env.numpy())
    return float((got - want).abs()[keep].mean()), float((state[:, None] - want).abs()[keep].mean())


def test_it_learns_a_toy_chunk_and_the_weights_decide_what_it_imitates(toy):
    meta, samples, frozen, size = toy
    assert samples["action"].shape[1] == 10  # 1 s at 10 fps
    # the frozen episode weighs 0 (the oracle): it learns every moving episode's chunk
    oracle = S.train_state_policy(meta, samples, (~frozen).float(), size, seed=0)
    assert oracle.history[-1] < 0.1 * oracle.history[0]
    for e in range(len(SPEEDS)):
        err, hold = _error(oracle, samples, e)
        assert err < 0.1 * hold, (e, err, hold)
    # uniform: at the frozen state 30 frozen samples outvote one moving one, and the L1 optimum
    # there is the freeze; the other episodes are still learnt
    uniform = S.train_state_policy(meta, samples, torch.ones(len(frozen)), size, seed=0)
    err, hold = _error(uniform, samples, 0, slice(F, F + 1))
    assert err > 0.7 * hold
    err, hold = _error(oracle, samples, 0, slice(F, F + 1))
    assert err < 0.1 * hold
    err, hold = _error(uniform, samples, 2)
    assert err < 0.1 * hold


def test_temporal_ensembling_is_acts_exponential_mean_of_every_chunks_prediction(toy):
    meta, samples, frozen, _ = toy
    m = 0.3  # large enough that a wrong order of the weights shows
    trained = S.train_state_policy(meta, samples, torch.ones(len(frozen)),
                                   S.StateChunkSize(steps=5, temporal_ensemble_coeff=m), seed=1)  # fmt: skip
    K = trained.model.chunk
    rng = np.random.default_rng(0)
    states = rng.normal(size=(25, 2, 14)).astype(np.float32)  # 25 frames of a batch of 2
    envs = rng.normal(size=(25, 2, 7)).astype(np.float32)
    act = S.closed_loop_fn(trained)
    got = np.stack([act(s, e) for s, e in zip(states, envs, strict=True)])
    chunks = np.stack(
        [S.predict_chunk(trained, s, e).numpy() for s, e in zip(states, envs, strict=True)]
    )
    for t in range(len(states)):
        first = max(0, t - K + 1)  # the oldest chunk that still covers frame t
        w = np.exp(-m * np.arange(t - first + 1))  # w_0: the oldest
        pred = np.stack([chunks[s, :, t - s] for s in range(first, t + 1)])
        want = (w[:, None, None] * pred).sum(0) / w.sum()
        np.testing.assert_allclose(got[t], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[0], chunks[0, :, 0], rtol=1e-6)
    # two chunks, by hand: frame 1 is (chunk_0[1] + e^-m chunk_1[0]) / (1 + e^-m)
    hand = (chunks[0, :, 1] + math.exp(-m) * chunks[1, :, 0]) / (1 + math.exp(-m))
    np.testing.assert_allclose(got[1], hand, rtol=1e-5, atol=1e-6)
    # a new closed-loop function starts a new ensemble
    np.testing.assert_allclose(S.closed_loop_fn(trained)(states[5], envs[5]), chunks[5, :, 0],
                               rtol=1e-6)  # fmt: skip


def test_the_schedule_warms_up_then_decays_to_zero():
    size = S.StateChunkSize(steps=1000, warmup_steps=100)
    assert S.lr_at(0, size) == pytest.approx(0.01) and S.lr_at(99, size) == pytest.approx(1.0)
    assert S.lr_at(550, size) == pytest.approx(0.5)  # half way through the cosine
    assert S.lr_at(999, size) == pytest.approx(0.5 * (1 + math.cos(math.pi * 899 / 900)))


def test_bad_inputs_are_named(toy):
    meta, samples, frozen, size = toy
    with pytest.raises(ValueError, match="every training weight is 0"):
        S.train_state_policy(meta, samples, torch.zeros(len(frozen)), size, seed=0)
    with pytest.raises(ValueError, match="weights for"):
        S.train_state_policy(meta, samples, torch.ones(3), size, seed=0)
    with pytest.raises(ValueError, match="chunks of 10 frames"):
        S.train_state_policy(meta, samples, torch.ones(len(frozen)),
                             S.StateChunkSize(chunk_s=2.0), seed=0)  # fmt: skip
    with pytest.raises(ValueError, match=r"no mean and std of 'observation\.environment_state'"):
        S.Normaliser.from_stats({"observation.state": {"mean": [0], "std": [1]}})
