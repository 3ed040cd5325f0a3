"""The policy A/B (experiments/exp_policy_ab.py): its statistics on cases computed by hand, and
a miniature of the whole pipeline (vf sim, extract, train, eval, weights, ACT, closed loop)."""

import json
import math

import numpy as np
import pytest

pytest.importorskip("lerobot")
pytest.importorskip("mujoco")

from features import policy_ab as P
from features.sim import closed_loop as C


def test_wilson_interval_matches_the_formula():
    from scipy.stats import binomtest

    for k, n in ((14, 20), (1, 50), (49, 50)):  # the paper's IWR arm (70 %), and near the ends
        ref = binomtest(k, n).proportion_ci(method="wilson")
        assert P.wilson(k, n) == pytest.approx((ref.low, ref.high), abs=1e-7)
    assert P.wilson(0, 10)[0] == 0.0 and P.wilson(10, 10)[1] == pytest.approx(1.0)
    assert all(math.isnan(x) for x in P.wilson(0, 0))


def test_mcnemar_uses_only_the_discordant_pairs():
    control = np.array([1, 1, 0, 0, 0, 0, 1, 0], bool)
    variant = np.array([1, 0, 1, 1, 1, 1, 1, 0], bool)
    r = P.mcnemar_exact(control, variant)
    assert (r["only_variant"], r["only_control"]) == (4, 1)
    assert r["p"] == pytest.approx(0.375)  # 2 * P(X <= 1), X ~ Bin(5, 1/2) = 2 * 6/32
    assert P.mcnemar_exact(control, control)["p"] == 1.0
    with pytest.raises(ValueError):
        P.mcnemar_exact(control, variant[:-1])


def test_fisher_on_the_papers_counts():
    # 17/20 against 14/20 (the paper's vf-mask against IWR): p = 0.45 as the paper reports
    assert P.fisher(17, 20, 14, 20) == pytest.approx(0.451, abs=1e-3)


def test_bad_frames_run_from_the_onset_to_the_takeover():
    rec = {"mistakes": [
        {"start_s": 1.05, "takeover": [2.0, 3.0]},  # repaired by the operator
        {"start_s": 0.0, "takeover": None},  # a policy's own retry: not a takeover's run-up
    ]}  # fmt: skip
    bad = C.bad_frames(rec, 40, 10)
    assert np.flatnonzero(bad).tolist() == list(range(10, 20))


def test_initial_conditions_do_not_depend_on_the_trial_count():
    a, b = C.initial_conditions("transfer-cube", 3, 7), C.initial_conditions("transfer-cube", 5, 7)
    assert np.array_equal(a, b[:3]) and not np.array_equal(a[0], a[1])


@pytest.mark.slow
@pytest.mark.long  # about 10 CPU-minutes (ten `vf` processes): `make test-long`
@pytest.mark.torch
def test_a_miniature_ab_pairs_every_variant_on_the_same_trials(tmp_path):
    from experiments import exp_policy_ab as X

    out = tmp_path / "ab"
    report = X.main([
        "--out", str(out), "--critic-episodes", "4", "--post-episodes", "3", "--height", "48",
        "--width", "64", "--critic-epochs", "2", "--policy-steps", "10", "--seeds", "0", "1",
        "--trials", "3", "--max-s", "2", "--jobs", "1",
    ])  # fmt: skip
    text = report.read_text()
    summary = json.loads((out / "summary.json").read_text())

    # Every variant has a complete row: counts, interval, four stages, the paired tests.
    main = {r[0]: r for r in summary["main"]}
    assert list(main) == list(X.VARIANTS)
    for v, row in main.items():
        assert len(row) == 14 and row[1].endswith("/6")  # 2 seeds x 3 trials
        assert all(0.0 <= x <= 1.0 for x in row[4:8])
        if v != X.CONTROL:
            assert 0.0 <= row[12] <= 1.0 and 0.0 <= row[13] <= 1.0
        assert f"| {v} |" in text
    assert set(summary["tests"]) == set(X.VARIANTS) - {X.CONTROL}
    assert len(summary["per_seed"]) == 2 * len(X.VARIANTS)
    for name in ("ab.png", "rollouts.png"):
        assert (out / name).stat().st_size > 0

    # Paired trials: every policy started from the same seeded cube poses.
    expected = C.initial_conditions(X.TASK, 3, 1016).round(6).tolist()
    for path in sorted((out / "trials").glob("*.json")):
        rec = json.loads(path.read_text())
        assert [t["objects"] for t in rec["trials"]] == expected, path.name

    # The oracle is zero exactly on the bad autonomous frames; uniform is 1 everywhere.
    import pyarrow.parquet as pq

    frames = X.frame_table(out / "data" / "post-state")
    masks = X.truth_masks(out / "data" / "post", frames)
    oracle = pq.read_table(out / "weights" / "oracle.parquet")["weight"].to_numpy()
    assert np.array_equal(oracle == 0, masks["bad"]) and masks["bad"].any()
    assert np.all(oracle[masks["takeover"]] == 9)
    assert np.all(pq.read_table(out / "weights" / "uniform.parquet")["weight"].to_numpy() == 1)
    # The sidecars of vf weights join the companion dataset frame for frame.
    for s in X.SCHEMES:
        side = pq.read_table(out / "weights" / f"{s}.parquet")
        assert side["index"].to_numpy().tolist() == frames["index"].tolist()

    # The weighted loss is ACT's own loss per sample: its batch mean is ACTPolicy.forward's.
    import torch

    ds = P.open_dataset(out / "data" / "post-state", 20)
    samples = P.materialise(ds)
    policy, pre, _ = P.build_policy(out / "data" / "post-state", P.PolicySize(dim_model=32), 0)
    policy.train()
    batch = pre({k: v[:16] for k, v in samples.items() if k != "index"})
    torch.manual_seed(3)
    reduced, _ = policy.forward(batch)
    torch.manual_seed(3)
    ours = float(P.per_sample_loss(policy, batch).mean().detach())
    assert ours == pytest.approx(float(reduced.detach()), 1e-5)
