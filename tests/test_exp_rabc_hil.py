"""RA-BC on the critic's progress beside vf weights (experiments/exp_rabc_hil.py), on a tiny
LeRobot dataset from lerobot's writer with hand-made predictions: lerobot's own RABCWeights
against RA-BC's equations worked by hand, the frame classes, and the report."""

import json

import numpy as np
import pytest

from experiments import exp_rabc_hil as X

FPS, STRIDE = 10, 5
LENGTHS = (40, 60, 30)
OFFSETS = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
# The critic's V_mc at its answers (every STRIDE frames). Episode 0: takeover-free, rises then
# flat; episode 1: rises, falls over the mistake (frames 20-29) and on into the takeover
# (frames 30-39), recovers from frame 35; episode 2: takeover-free, falls after frame 10.
V_MC = {
    0: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.5],
    1: [0.0, 0.1, 0.2, 0.3, 0.4, 0.25, 0.1, 0.05, 0.3, 0.4, 0.5, 0.6],
    2: [0.3, 0.35, 0.4, 0.3, 0.2, 0.1],
}
TAKEOVER = {1: range(30, 40)}
# intervals.csv: 0.7 and 1.9 s are not exact in float32; episode 1's mistake ends where the
# operator hands back; episode 2's is a failure's [t_fail, end)
INTERVALS_CSV = """episode,outcome,start_1,end_1,start_2,end_2,start_3,end_3,stages_done,reason
0,success,0.7,1.9,,,,,,missed grasp, recovered
1,success,2.0,4.0,,,,,,
2,failure,1.5,3.0,,,,,1,dropped
"""


def takeover(e: int, k: int) -> bool:
    return k in TAKEOVER.get(e, ())


def expected_classes() -> np.ndarray:
    cls = []
    for e, n in enumerate(LENGTHS):
        for k in range(n):
            if takeover(e, k):
                cls.append("takeover")
            elif e == 1:
                bad = 20 <= k < 30
                cls.append("bad_autonomous_takeover_ep" if bad else "other_autonomous_takeover_ep")
            else:
                bad = 7 <= k < 19 if e == 0 else 15 <= k
                cls.append("bad_takeover_free_ep" if bad else "other_takeover_free_ep")
    return np.array(cls, object)


def progress(e: int, head: str) -> np.ndarray:
    """progress_sparse (the causal hold) or progress_dense (linear, held at the ends) by hand."""
    k = np.arange(LENGTHS[e])
    answers = np.asarray(V_MC[e])
    if head == "sparse":
        return answers[k // STRIDE]
    return np.interp(k, np.arange(len(answers)) * STRIDE, answers)


def rabc_by_hand(chunk: int, head: str, kappa=0.01, eps=1e-6):
    """RA-BC's Eq. 8-9 written out: delta = p[min(t + C, last)] - p[t] within the episode;
    mu = max(mean delta, 0), sigma = max(std delta, eps) over every frame; w = 1 above kappa,
    clip((delta - (mu - 2 sigma)) / (4 sigma + eps), 0, 1) for 0 <= delta <= kappa, else 0."""
    deltas = []
    for e, n in enumerate(LENGTHS):
        p = progress(e, head)
        deltas.append(p[np.minimum(np.arange(n) + chunk, n - 1)] - p)
    d = np.concatenate(deltas)
    mu, sigma = max(d.mean(), 0.0), max(d.std(), eps)
    soft = np.clip((d - (mu - 2 * sigma)) / (4 * sigma + eps), 0, 1)
    w = np.where(d > kappa, 1.0, np.where(d >= 0, soft, 0.0))
    return d, w, mu, sigma


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny

    from vfjax.formats.predictions import write_predictions

    base = tmp_path_factory.mktemp("rabc")
    root = tiny.write_v30(
        base / "dataset", lengths=LENGTHS, cameras=("cam_high",), size=(16, 16),
        with_takeover=False, extra={"intervention": ("bool", takeover)},
    )  # fmt: skip
    (root / "annotations").mkdir()
    (root / "annotations" / "intervals.csv").write_text(INTERVALS_CSV)
    cols = {c: [] for c in ("episode", "index", "frame_index", "takeover", "v_mc", "v_bin")}
    for e, n in enumerate(LENGTHS):
        for j, k in enumerate(range(0, n, STRIDE)):
            bad = e == 1 and 20 <= k < 30  # the binary head flags episode 1's run-up
            for c, v in zip(cols, (e, OFFSETS[e] + k, k, takeover(e, k), V_MC[e][j],
                                   0.2 if bad else 0.9), strict=True):  # fmt: skip
                cols[c].append(v)
    c = {k: np.asarray(v) for k, v in cols.items()}
    m = len(c["episode"])
    write_predictions({
        **c, "dataset": np.zeros(m, np.int64), "episode_index": c["episode"],
        "timestamp": c["frame_index"] / FPS, "source": ["hil"] * m, "split": ["train"] * m,
        "p_fail": 1 - c["v_bin"], **{k: np.full(m, np.nan) for k in ("label_mc", "label_bin")},
        **{k: np.ones(m) for k in ("weight_mc", "mask_bin")},
    }, base / "run" / "eval" / "predictions.parquet")  # fmt: skip
    out = base / "report"
    summary = X.main(["--demo", str(base), "--out", str(out)])
    return base, out, summary


def test_frame_classes_from_the_flag_and_the_intervals(tmp_path):
    path = tmp_path / "intervals.csv"
    path.write_text(INTERVALS_CSV)
    intervals = X.read_intervals(path)
    assert intervals == {0: [(0.7, 1.9)], 1: [(2.0, 4.0)], 2: [(1.5, 3.0)]}
    episode = np.concatenate([np.full(n, e) for e, n in enumerate(LENGTHS)])
    k = np.concatenate([np.arange(n) for n in LENGTHS])
    flag = np.array([takeover(e, f) for e, f in zip(episode, k, strict=True)])
    t = (k / FPS).astype(np.float32)  # as the dataset stores it: 0.7 is 0.69999999 there
    inside = X.in_intervals(episode, t, intervals)
    assert inside[7] and not inside[6] and not inside[19] and inside[18]
    cls = X.frame_classes(episode, flag, inside)
    np.testing.assert_array_equal(cls, expected_classes())
    ends = X.endpoints(np.arange(len(cls), dtype=float), cls)
    assert {key: e["frames"] for key, e in ends.items()} == {
        "takeover": 10, "bad_autonomous_takeover_ep": 10, "other_autonomous_takeover_ep": 40,
        "bad_takeover_free_ep": 12 + 15, "other_takeover_free_ep": 28 + 15,
        "takeover_free_ep": 70,
    }  # fmt: skip


def test_lerobots_rabc_against_its_equations_by_hand(demo):
    _, out, _ = demo
    index = np.arange(sum(LENGTHS))
    cls = expected_classes()
    r = X.rabc_frame_weights(out / "progress.parquet", index, chunk_size=5, head_mode="sparse")
    d, w, mu, sigma = rabc_by_hand(5, "sparse")
    np.testing.assert_allclose(r["delta"], d, atol=1e-6)
    assert r["stats"]["delta_mean"] == pytest.approx(mu, rel=1e-5)
    assert r["stats"]["delta_std"] == pytest.approx(sigma, rel=1e-5)
    np.testing.assert_allclose(r["weight"], w, atol=1e-5)
    # worked out: a rising progress over the chunk gives 1, a falling one 0, a flat one the ramp
    ep1 = r["weight"][OFFSETS[1] : OFFSETS[1] + 60]
    np.testing.assert_array_equal(ep1[:20], 1)  # +0.1 per chunk
    np.testing.assert_array_equal(ep1[20:35], 0)  # the run-up and the first takeover frames
    np.testing.assert_array_equal(ep1[35:55], 1)  # the operator's recovery and after
    ramp = np.clip((0 - (mu - 2 * sigma)) / (4 * sigma + 1e-6), 0, 1)
    assert 0 < ramp < 1
    np.testing.assert_allclose(ep1[55:], ramp, rtol=1e-5)  # flat: the last answer held
    ends = X.endpoints(r["weight"], cls)
    assert ends["takeover"] == {"frames": 10, "zero_share": 0.5, "below_0_1_share": 0.5,
                                "mean": 0.5}  # fmt: skip
    assert ends["bad_autonomous_takeover_ep"]["zero_share"] == 1.0
    assert ends["other_autonomous_takeover_ep"]["mean"] == pytest.approx((35 + 5 * ramp) / 40)


def test_report_has_every_arm_against_the_equations_and_the_schemes(demo):
    _, out, summary = demo
    cls = expected_classes()
    assert summary["policy_chunk_sizes"] == {
        "ACTConfig": 100, "PI0Config": 50, "PI05Config": 50, "SmolVLAConfig": 50,
    }  # fmt: skip
    rabc_arms = [f"RA-BC {h} C={c}" for c in (100, 50) for h in ("sparse", "dense")]
    vf_arms = [f"vf {s}" for s in ("iwr", "vf-mask", "soft", "awr")]
    assert list(summary["arms"]) == rabc_arms + vf_arms
    for c in (100, 50):
        for head in ("sparse", "dense"):
            _, w, mu, _ = rabc_by_hand(c, head)
            arm = summary["arms"][f"RA-BC {head} C={c}"]
            assert summary["rabc"][f"RA-BC {head} C={c}"]["delta_mean"] == pytest.approx(mu)
            for key, e in X.endpoints(w, cls).items():
                assert arm[key]["frames"] == e["frames"]
                for f in ("zero_share", "below_0_1_share", "mean"):
                    assert arm[key][f] == pytest.approx(e[f], abs=1e-6), (c, head, key, f)
    arms = summary["arms"]
    for a in vf_arms:  # the paper's floor on the operator's frames, every scheme
        assert arms[a]["takeover"] == {"frames": 10, "zero_share": 0.0, "below_0_1_share": 0.0,
                                       "mean": 9.0}  # fmt: skip
        assert arms[a]["takeover_free_ep"]["mean"] == 1.0
    assert arms["vf vf-mask"]["bad_autonomous_takeover_ep"]["zero_share"] == 1.0
    assert arms["vf vf-mask"]["other_autonomous_takeover_ep"]["zero_share"] == 0.0
    assert arms["vf iwr"]["bad_autonomous_takeover_ep"]["mean"] == 1.0
    assert arms["vf soft"]["bad_autonomous_takeover_ep"]["mean"] == pytest.approx(0.1 + 0.9 * 0.2)
    report = (out / "report.md").read_text()
    header = "| frame class | frames | " + " | ".join(rabc_arms + vf_arms) + " |"
    assert header in report
    assert "| takeover frames (operator's correction) | 10 | " in report
    row = next(r for r in report.splitlines() if r.startswith("| bad autonomous, takeover"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "10" and cells[2 + 4 + 1] == "100% / 100% / 0.00"  # vf-mask
    assert cells[2 + 4] == "0% / 0% / 1.00"  # iwr
    assert json.loads((out / "summary.json").read_text())["arms"] == summary["arms"]
    assert {p.name for p in out.glob("*.parquet")} == {
        "progress.parquet",
        *(f"weights-{s}.parquet" for s in ("iwr", "vf-mask", "soft", "awr")),
    }
