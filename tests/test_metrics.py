"""The metrics against hand-computed cases."""

import warnings

import numpy as np
import pytest

from vfjax import metrics as M


def test_value_metrics_by_hand():
    out = M.value_metrics([0.5, 1.0, 0.0], [0.5, 0.8, 0.2], np.array([True, True, False]))
    assert out.mse == pytest.approx(0.08 / 3)
    assert out.mae == pytest.approx(0.4 / 3)
    assert (out.mean_v_success, out.mean_v_fail, out.delta_v) == pytest.approx((0.75, 0.0, 0.75))


def test_auroc_and_average_precision_on_the_textbook_case():
    score, pos = np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)
    assert M.auroc(score, pos) == pytest.approx(0.75)
    # Ranked 0.8 (+), 0.4 (-), 0.35 (+), 0.1 (-): precision 1 at recall 1/2, 2/3 at recall 1.
    assert M.average_precision(score, pos) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert M.auroc([0.5, 0.5], np.array([False, True])) == 0.5
    assert np.isnan(M.auroc([0.1, 0.2], np.array([True, True])))
    fpr, tpr, _ = M.roc_curve(score, pos)
    assert fpr[-1] == 1.0 and tpr[-1] == 1.0 and np.all(np.diff(fpr) >= 0)


def test_roc_curve_and_sustained_alerts_equal_their_definitions_at_any_size():
    rng = np.random.default_rng(0)
    for n in (1, 7, 500):
        score = rng.integers(0, 20, n) / 20.0  # many ties
        pos = rng.random(n) < 0.3
        fpr, tpr, thr = M.roc_curve(score, pos)
        want = np.unique(score)[::-1]
        np.testing.assert_array_equal(thr, np.r_[np.inf, want])
        with warnings.catch_warnings():  # the definition's mean of no negatives is NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            np.testing.assert_array_equal(tpr[1:], [(score[pos] >= t).mean() for t in want])
            np.testing.assert_array_equal(fpr[1:], [(score[~pos] >= t).mean() for t in want])
        alert = rng.random(n) < 0.6
        for k in (1, 2, 3):
            run = [0] * n
            for i, a in enumerate(alert):
                run[i] = (run[i - 1] + 1 if i else 1) if a else 0
            assert M.sustained_alerts(alert, k).tolist() == [r >= k for r in run]
    assert M.sustained_alerts([], 2).tolist() == []


def test_ranking_metrics_equal_scikit_learns():
    """The hand-written AUROC, AP and ROC curve (numpy in the core, no scikit-learn dependency:
    docs/design.md) against scikit-learn's own, with many ties, at several sizes and balances."""
    skm = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(16)
    for n, p, levels in ((5, 0.4, 3), (200, 0.1, 10), (3000, 0.5, 1000)):
        score = rng.integers(0, levels, n) / levels
        pos = rng.random(n) < p
        pos[:2] = [True, False]  # both classes present
        assert M.auroc(score, pos) == pytest.approx(skm.roc_auc_score(pos, score), abs=1e-12)
        assert M.average_precision(score, pos) == pytest.approx(
            skm.average_precision_score(pos, score), abs=1e-12
        )
        fpr, tpr, thr = M.roc_curve(score, pos)
        sk_fpr, sk_tpr, sk_thr = skm.roc_curve(pos, score, drop_intermediate=False)
        np.testing.assert_allclose(fpr, sk_fpr, atol=1e-12)
        np.testing.assert_allclose(tpr, sk_tpr, atol=1e-12)
        np.testing.assert_array_equal(thr[1:], sk_thr[1:])  # sklearn's first is max + 1 or inf


def test_threshold_at_a_matched_false_positive_rate():
    neg = np.arange(100) / 100
    t = M.threshold_at_fpr(np.r_[neg, 2.0], np.r_[np.zeros(100, bool), True], 0.05)
    assert t == pytest.approx(0.95)
    assert np.mean(neg >= t) == pytest.approx(0.05)
    ties = M.threshold_at_fpr(np.r_[np.zeros(90), np.ones(10)], np.zeros(100, bool), 0.05)
    assert np.mean(np.r_[np.zeros(90), np.ones(10)] >= ties) <= 0.05
    # Ten tied negatives at 1.0 are 10 %: the lowest threshold that keeps them out, just above.
    assert ties == np.nextafter(1.0, np.inf)


def test_sustained_alerts_and_onset_lead():
    assert M.sustained_alerts([0, 1, 0, 1, 1, 1, 0], 2).tolist() == [0, 0, 0, 0, 1, 1, 0]
    t = np.arange(20) * 0.5
    p = (t >= 4.0).astype(float)
    (hit,) = M.onset_detection(t, p, [5.0], 0.5, min_samples=2)
    # sustained from 4.5 s (sample 9)
    assert hit == M.OnsetMatch(onset=5.0, lead_s=0.5, before=True, alert_index=9)
    (late,) = M.onset_detection(t, (t >= 6.0).astype(float), [5.0], 0.5, min_samples=2)
    assert late.lead_s == -1.5 and not late.before
    (miss,) = M.onset_detection(t, np.zeros(20), [5.0], 0.5)
    assert np.isnan(miss.lead_s) and not miss.before and miss.alert_index == -1
    # An alert raised at 0.5 s, before the 2 s window opens, and still on belongs to no onset:
    # no lead of "the window's length".
    (old,) = M.onset_detection(t, (t >= 0.0).astype(float), [5.0], 0.5, window_s=2.0)
    assert np.isnan(old.lead_s) and not old.before
    # A second alert that begins inside the window is the one matched.
    p2 = ((t < 1.5) | (t >= 4.0)).astype(float)
    (again,) = M.onset_detection(t, p2, [5.0], 0.5, window_s=2.0)
    assert again.lead_s == 0.5 and again.alert_index == 9


def test_takeover_detection_as_the_paper_counts_it():
    t = np.arange(40) * 0.5  # 0 to 19.5 s
    # A sustained alert raised at 2.0 s, 12 s before the 14 s takeover, still on at it: detected
    # under the paper's counting, its lead the first on-sample of the 10 s window (4.0 s) ...
    early = (t >= 1.5).astype(float)
    (hit,) = M.takeover_detection_paper(t, early, [14.0], 0.5, min_samples=2, window_s=10.0)
    assert hit == M.PaperTakeoverMatch(onset=14.0, detected=True, lead_s=10.0)
    # ... and not under the project's, which matches only an alert beginning in its window.
    (old,) = M.onset_detection(t, early, [14.0], 0.5, min_samples=2, window_s=10.0)
    assert not old.before and np.isnan(old.lead_s)
    # An alert raised 1 s after the takeover: the project's lead is -1 s, the paper's a miss.
    late = (t >= 14.5).astype(float)
    (miss,) = M.takeover_detection_paper(t, late, [14.0], 0.5)
    assert not miss.detected and np.isnan(miss.lead_s)
    assert M.onset_detection(t, late, [14.0], 0.5)[0].lead_s == -1.0
    # An alert on only at the takeover's own sample is not before it; one that ended within the
    # window still counts; a single-sample blip is no alert.
    (at,) = M.takeover_detection_paper(t, (t >= 13.5).astype(float), [14.0], 0.5)
    assert not at.detected
    (ended,) = M.takeover_detection_paper(t, ((t >= 8.0) & (t < 10.0)).astype(float), [14.0], 0.5)
    assert ended.detected and ended.lead_s == 5.5
    (blip,) = M.takeover_detection_paper(t, (t == 12.0).astype(float), [14.0], 0.5)
    assert not blip.detected


def test_false_alarms_per_minute():
    t = np.arange(240) * 0.5  # two minutes
    p = np.zeros(240)
    p[[10, 11, 50, 51, 52, 100]] = 1.0  # two sustained alarms and one blip
    alarms, minutes = M.false_alarms_per_minute(t, p, np.ones(240, bool), 0.5, min_samples=2)
    assert (alarms, minutes) == (2, 2.0)
    exclude = np.zeros(240, bool)
    exclude[51] = True  # the second alarm begins at sample 51 and was matched to an onset
    assert M.false_alarms_per_minute(t, p, np.ones(240, bool), 0.5, 2, exclude=exclude)[0] == 1


def test_value_order_correlation():
    assert M.value_order_correlation(np.linspace(0.2, 1, 30)) == pytest.approx(1.0)
    assert M.value_order_correlation(np.linspace(1, 0.2, 30)) == pytest.approx(-1.0)
    assert np.isnan(M.value_order_correlation(np.ones(5)))


def test_conformal_threshold_covers_fresh_negatives():
    rng = np.random.default_rng(0)
    t = M.conformal_threshold(rng.uniform(size=999), alpha=0.05)
    fresh = rng.uniform(size=100_000)
    assert np.mean(fresh >= t) == pytest.approx(0.05, abs=0.01)
    assert M.conformal_threshold(np.arange(10.0), alpha=0.05) == np.inf  # too few to promise 5 %


def test_bootstrap_ci_is_seeded_and_brackets_the_estimate():
    per_episode = list(np.random.default_rng(1).normal(0.5, 0.1, size=40))
    est, lo, hi = M.bootstrap_ci(per_episode, np.mean, n_boot=500)
    assert lo < est < hi and hi - lo < 0.1
    assert M.bootstrap_ci(per_episode, np.mean, n_boot=500) == (est, lo, hi)


def test_bootstrap_leaves_out_undefined_draws_and_counts_them():
    # The statistic is undefined (NaN) on a resample without the one positive episode.
    items = [1.0] + [0.0] * 9
    est, draws = M.bootstrap_draws(items, lambda s: np.mean(s) if max(s) else np.nan, n_boot=400)
    # P(a resample of 10 misses item 0) = 0.9^10, about 35 %: about 260 of 400 draws count.
    assert est == 0.1 and 200 < len(draws) < 320 and np.all(np.isfinite(draws))
