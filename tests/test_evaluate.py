"""Evaluation: the report's figures on a hand-made trace, and predictions of a trained run."""

import json
from dataclasses import replace
from pathlib import Path

import matplotlib.image
import numpy as np
import pyarrow.parquet as pq
import pytest
from toy import toy_corpus, toy_store

from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.eval_run import write_metrics
from vfjax.evaluate import EvaluatedRun, Metrics, evaluate, onset_episodes, read_metrics
from vfjax.formats.predictions import PREDICTION_COLUMNS
from vfjax.predict import EpisodeInfo, Predictions, members_subset, mistake_segments, predict
from vfjax.report import Extras, write_report
from vfjax.run import fit
from vfjax.rundir import load_run
from vfjax.train import HParams, stack_members

GOLDEN = Path(__file__).parent / "data" / "eval"
RANDOM = "toy RANDOM-INITIALISED (seed 0, no pretrained weights: features carry no visual meaning)"


def hand_made():
    """Two validation episodes of 10 samples (0.5 s apart), values chosen to compute by hand.

    A: a clean success; p_fail 0.1 with one single-sample blip to 0.6.
    B: a failure after one stage with a mistake from 2.0 s: p_fail rises to 0.7 and 0.8 at
       1.0 s and 1.5 s (before the onset), then 0.9 except one 0.5.
    """
    t = np.tile(np.arange(10) * 0.5, 2)
    label_a = np.linspace(0.1, 1.0, 10)
    p_a = np.array([0.1, 0.1, 0.1, 0.6, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    p_b = np.array([0.1, 0.2, 0.7, 0.8, 0.9, 0.9, 0.9, 0.9, 0.5, 0.9])
    label_bin = np.r_[np.ones(10), (np.arange(10) * 0.5 < 2.0).astype(float)]
    v_mc = np.r_[label_a + 0.1, np.full(10, 0.2)]
    cols = {
        "episode": np.repeat([0, 1], 10), "dataset": np.zeros(20, int),
        "episode_index": np.repeat([0, 1], 10), "index": np.arange(20) * 15,
        "frame_index": np.tile(np.arange(10) * 15, 2), "timestamp": t,
        "source": np.array(["rollout"] * 20), "split": np.array(["val"] * 20),
        "takeover": np.zeros(20, bool), "v_mc": v_mc, "p_fail": np.r_[p_a, p_b],
        "v_bin": 1 - np.r_[p_a, p_b], "label_mc": np.r_[label_a, np.full(10, 0.2)],
        "label_bin": label_bin, "weight_mc": np.ones(20), "mask_bin": np.ones(20),
    }  # fmt: skip
    episodes = [
        EpisodeInfo(0, "rollout", "success", "val", 0, 10, 5.0),
        EpisodeInfo(1, "rollout", "failure", "val", 10, 10, 5.0, stages_done=1,
                    segments=[(2.0, 5.0)]),
    ]  # fmt: skip
    return Predictions(cols, v_mc[None], np.r_[p_a, p_b][None], episodes, RANDOM, 0.5)


def golden_trace():
    """Two members over five episodes of 12 samples (0.5 s apart), one of them a training
    episode: every signature, a takeover, masked frames and a source without rollouts, so that
    metrics.json has every key it can have (the golden files under tests/data/eval/)."""
    rng = np.random.default_rng(7)
    n = 12
    kinds = [  # (source, outcome, split, stages_done, segments, takeovers)
        ("expert", "success", "val", None, [], []),
        ("rollout", "success", "val", None, [(2.0, 3.5)], []),
        ("hil", "failure", "val", 1, [(3.0, 6.0)], [3.5]),
        ("rollout", "failure", "val", 0, [(1.0, 6.0)], []),
        ("rollout", "success", "train", None, [], []),
    ]
    k = len(kinds)
    t = np.tile(np.arange(n) * 0.5, k)
    label_mc = np.concatenate([np.linspace(0.1, 1.0 if o == "success" else 0.3, n)
                               for _, o, *_ in kinds])  # fmt: skip
    label_bin = np.ones(n * k)
    for i, (*_, segs, _) in enumerate(kinds):
        for s, e in segs:
            label_bin[i * n : (i + 1) * n][(t[:n] >= s) & (t[:n] < e)] = 0.0
    mask_bin = np.ones(n * k)
    mask_bin[[5, 30]] = 0.0
    v_mc = np.clip(label_mc[None] + rng.normal(0, 0.1, (2, n * k)), 0, 1)
    p_fail = np.clip((1 - label_bin)[None] * 0.3 + rng.uniform(0, 0.9, (2, n * k)), 0, 1)
    takeover = np.zeros(n * k, bool)
    takeover[2 * n + 7 : 2 * n + 9] = True
    cols = {
        "episode": np.repeat(np.arange(k), n), "dataset": np.zeros(n * k, int),
        "episode_index": np.repeat(np.arange(k), n), "index": np.arange(n * k),
        "frame_index": np.tile(np.arange(n), k), "timestamp": t,
        "source": np.repeat([s for s, *_ in kinds], n),
        "split": np.repeat([s for _, _, s, *_ in kinds], n),
        "takeover": takeover, "v_mc": v_mc.mean(0), "p_fail": p_fail.mean(0),
        "v_bin": 1 - p_fail.mean(0), "label_mc": label_mc, "label_bin": label_bin,
        "weight_mc": np.ones(n * k), "mask_bin": mask_bin,
    }  # fmt: skip
    episodes = [
        EpisodeInfo(i, src, out, split, i * n, n, n * 0.5, stages_done=done, segments=segs,
                    takeover_starts=tk)
        for i, (src, out, split, done, segs, tk) in enumerate(kinds)
    ]  # fmt: skip
    return Predictions(cols, v_mc, p_fail, episodes, "dinov3-vit-s16 (golden)", 0.5)


PAPER_KEYS = ["paper_detected_before_takeover_share", "paper_median_takeover_lead_s"]
EPISODE_KEYS = ["onset_episodes", "onset_episodes_detected_before_share"]  # newer still
NEWER_KEYS = PAPER_KEYS + EPISODE_KEYS
GOLDEN_HPARAMS = [
    {"seed": 0, "lr": 0.001, "label_shape": 0},
    {"seed": 1, "lr": 0.001, "label_shape": 2},
]
GOLDEN_TAIL = {
    "split_source": "the run's own validation episodes, never trained on",
    "run": "/runs/golden",
    "store": "/stores/golden",
    "config": "tiny",
}


def test_metrics_json_keeps_its_bytes(tmp_path):
    # The golden files were written by the evaluation code before its metrics were typed: the
    # same predictions must give the same metrics.json, byte for byte (keys, order, nulls).
    pred, kw = golden_trace(), dict(fpr=0.1, sustain=2, window_s=3.0, n_boot=40, seed=1)
    m = evaluate(pred, **kw)
    m = replace(m, source=EvaluatedRun(**GOLDEN_TAIL), members_hparams=GOLDEN_HPARAMS)
    mm = evaluate(members_subset(pred, [1]), **kw)
    mm = replace(mm, members_hparams=[GOLDEN_HPARAMS[1]])
    one = hand_made()
    one.episodes[1].split = "train"
    for name, metrics in (("run", m), ("member-1", mm),
                          ("one-episode", evaluate(one, fpr=0.01, n_boot=0))):  # fmt: skip
        write_metrics(tmp_path / f"{name}.json", metrics)
        # The golden files predate the paper's takeover counting and the per-episode count, the
        # detection record's last four keys: without them the file is the same, byte for byte ...
        written = json.loads((tmp_path / f"{name}.json").read_text())
        assert list(written["detection"])[-4:] == NEWER_KEYS
        for key in NEWER_KEYS:
            del written["detection"][key]
        assert json.dumps(written, indent=2) + "\n" == (GOLDEN / f"{name}.json").read_text()
        assert read_metrics(tmp_path / f"{name}.json") == metrics
        # ... and an older file reads back to the same records, the new figures null.
        older = replace(metrics.detection, **dict.fromkeys(NEWER_KEYS))
        assert read_metrics(GOLDEN / f"{name}.json") == replace(metrics, detection=older)
    # The golden run's takeover (3.5 s) is flagged 1 s late: no detection either way.
    assert m.detection.median_takeover_lead_s == -1.0
    assert m.detection.paper_detected_before_takeover_share == 0.0
    assert m.detection.paper_median_takeover_lead_s is None


def test_every_figure_on_a_hand_made_trace():
    m = evaluate(hand_made(), fpr=0.2, sustain=2, n_boot=0)
    v, d = m.value, m.detection
    assert v.mse == pytest.approx(10 * 0.01 / 20)
    assert v.mae == pytest.approx(0.05)
    assert v.mean_v_fail == pytest.approx(0.2)
    assert v.delta_v == pytest.approx(np.mean(np.linspace(0.1, 1.0, 10) + 0.1) - 0.2)
    assert v.voc_median == pytest.approx(1.0)
    # 14 negatives (0.1 x 10, 0.2, 0.6, 0.7, 0.8), 6 positives (0.9 x 5, 0.5).
    assert d.frames == 20 and d.positive_frames == 6
    assert d.auroc == pytest.approx(81 / 84)
    assert d.average_precision == pytest.approx(5 / 6 + (1 / 6) * (6 / 9))
    # At most floor(0.2 * 14) = 2 negatives may alert: the threshold is the second largest, 0.7.
    assert d.threshold == pytest.approx(0.7)
    assert d.fpr_at_threshold == pytest.approx(2 / 14)
    assert d.tpr_at_threshold == pytest.approx(5 / 6)
    # B's alert is sustained (two samples in a row) at 1.5 s: 0.5 s before the 2.0 s onset.
    assert d.onsets == 1 and d.detected_before_share == 1.0
    assert d.median_lead_s == pytest.approx(0.5)
    # A's single blip never alerts; B's run starts on a good frame (1.5 s) but is the early
    # warning of the 2.0 s onset, so it is not also a false alarm: 0 in 14 good samples.
    assert d.false_alarms == 0 and d.negative_minutes == pytest.approx(14 * 0.5 / 60)
    assert d.false_alarms_per_minute == 0.0
    el = m.episode_level
    assert el.failed_flagged_share == 1.0 and el.mean_detection_time_frac == 1.5 / 5.0
    assert el.clean_success_flagged_share == 0.0
    assert m.signatures["clean-success"].episode == 0
    assert m.signatures["early-collapse"].episode == 1
    assert m.signatures["success-with-retry"] is None
    assert m.alert.threshold == pytest.approx(0.7) and m.alert.rule == "matched-fpr"
    json.dumps(m.to_dict(), allow_nan=False)  # JSON-clean: no NaN anywhere


def test_a_sustained_alert_needs_the_configured_run_of_samples():
    # With sustain=3 B's alert completes at 2.0 s (0.7, 0.8, 0.9): at the onset, not before.
    d = evaluate(hand_made(), fpr=0.2, sustain=3, n_boot=0).detection
    assert d.detected_before_share == 0.0 and d.median_lead_s == 0.0
    d = evaluate(hand_made(), fpr=0.2, sustain=1, n_boot=0).detection
    assert d.median_lead_s == pytest.approx(1.0)


def test_an_alert_long_before_the_onset_is_a_false_alarm_not_a_detection():
    # With a 1 s window B's alert (raised at 1.5 s, still on) began before the window opens.
    d = evaluate(hand_made(), fpr=0.2, sustain=2, window_s=0.4, n_boot=0).detection
    assert d.detected_before_share == 0.0 and d.detected_share == 0.0
    assert d.false_alarms == 1
    assert d.false_alarms_per_minute == pytest.approx(1 / (14 * 0.5 / 60))


def test_a_takeover_counts_as_caught_when_an_alert_precedes_it():
    pred = hand_made()
    pred.episodes[1].takeover_starts = [2.5]  # the operator reacts 0.5 s after the mistake
    d = evaluate(pred, fpr=0.2, sustain=2, n_boot=0).detection
    assert d.takeovers == 1 and d.detected_before_takeover_share == 1.0
    assert d.median_takeover_lead_s == pytest.approx(1.0)


def alerting(*episodes):
    """Successes of 40 samples (0.5 s apart, 0 to 19.5 s), one per `(alert_from, takeover)`:
    p_fail 0.9 from `alert_from` s to the end (None: never), 0.1 before. The 0.9 frames are the
    positives, so every good frame scores 0.1 and any 0.9 alerts at the 5 % threshold; with
    two samples to sustain, the alert is raised 0.5 s after `alert_from`."""
    n, k = 40, len(episodes)
    t = np.tile(np.arange(n) * 0.5, k)
    alert = np.concatenate([t[:n] >= (a if a is not None else np.inf) for a, _ in episodes])
    p = np.where(alert, 0.9, 0.1)
    cols = {
        "timestamp": t, "source": np.array(["hil"] * n * k), "takeover": np.zeros(n * k, bool),
        "v_mc": 1 - p, "p_fail": p, "label_mc": np.full(n * k, 0.5),
        "label_bin": (~alert).astype(float), "mask_bin": np.ones(n * k),
    }  # fmt: skip
    eps = [
        EpisodeInfo(i, "hil", "success", "val", i * n, n, 20.0, takeover_starts=[tk])
        for i, (_, tk) in enumerate(episodes)
    ]
    return Predictions(cols, cols["v_mc"][None], p[None], eps, RANDOM, 0.5)


def test_an_alert_on_since_before_the_window_is_the_papers_detection_not_the_projects():
    # Raised at 2.0 s, 12 s before the 14 s takeover, and still on at it: the paper counts it,
    # its lead capped at the 10 s window (first on-sample inside it: 4.0 s); the project's
    # counting matches only an alert that begins within the window.
    d = evaluate(alerting((1.5, 14.0)), sustain=2, window_s=10.0, n_boot=0).detection
    assert d.takeovers == 1
    assert d.paper_detected_before_takeover_share == 1.0
    assert d.paper_median_takeover_lead_s == 10.0
    assert d.detected_before_takeover_share == 0.0 and d.median_takeover_lead_s is None


def test_an_alert_after_the_takeover_has_a_negative_lead_only_in_the_projects_counting():
    # Raised at 15.0 s, 1 s after the takeover.
    d = evaluate(alerting((14.5, 14.0)), sustain=2, n_boot=0).detection
    assert d.detected_before_takeover_share == 0.0 and d.median_takeover_lead_s == -1.0
    assert d.paper_detected_before_takeover_share == 0.0
    assert d.paper_median_takeover_lead_s is None  # over detected takeovers only: none


def test_the_papers_median_lead_is_over_the_detected_takeovers(tmp_path):
    # One takeover flagged 2 s before (raised at 12.0 s), one never flagged.
    pred = alerting((11.5, 14.0), (None, 14.0))
    m = evaluate(pred, sustain=2, n_boot=0)
    d = m.detection
    assert d.takeovers == 2
    assert d.paper_detected_before_takeover_share == 0.5
    assert d.paper_median_takeover_lead_s == 2.0
    assert d.detected_before_takeover_share == 0.5 and d.median_takeover_lead_s == 2.0
    report = write_report(tmp_path, pred, m, run_dir=tmp_path).read_text()
    assert "| flagged before takeover, the paper's way | 0.500 |" in report
    assert "| median lead before takeover, the paper's way | 2.000 s |" in report


def test_onset_episodes_are_counted_once_each_by_their_first_onset(tmp_path):
    # Two episodes of 40 samples (0 to 19.5 s): the first with onsets at 6 s and 14 s, its alert
    # raised at 12.0 s (2 s before the second onset, 6 s after the first: late for it); the
    # second with one onset at 14 s and the same alert (2 s before it). Per onset: 2 of 3
    # flagged before; per onset episode, by its first onset: 1 of 2.
    pred = alerting((11.5, 14.0), (11.5, 14.0))
    pred.episodes[0].segments = [(6.0, 8.0), (14.0, 16.0)]
    pred.episodes[1].segments = [(14.0, 16.0)]
    m = evaluate(pred, sustain=2, window_s=10.0, n_boot=0)
    d = m.detection
    assert d.onsets == 3 and d.detected_before_share == pytest.approx(2 / 3)
    assert d.onset_episodes == 2 and d.onset_episodes_detected_before_share == 0.5
    firsts = onset_episodes(pred, split="val", threshold=d.threshold, window_s=10.0)
    assert [(o.episode, o.onset, o.before) for o in firsts] == [(0, 6.0, False), (1, 14.0, True)]
    report = write_report(tmp_path, pred, m, run_dir=tmp_path).read_text()
    assert "| onset episodes flagged before onset | 0.500 | counted per episode" in report
    assert "share of the 2 episodes with a mistake" in report


def test_the_report_of_a_run_without_v_mc_says_its_v_mc_figures_mean_nothing(tmp_path):
    pred = alerting((11.5, 14.0))
    m = evaluate(pred, sustain=2, n_boot=0)
    banner = "**This run did not learn V_mc** (train.mc_weight=0"
    assert banner not in write_report(tmp_path / "a", pred, m, run_dir=tmp_path).read_text()
    off = Extras(mc_learnt=False)
    report = write_report(tmp_path / "b", pred, m, run_dir=tmp_path, extras=off).read_text()
    assert banner in report


def test_a_metrics_json_from_before_the_papers_takeover_counting_still_loads():
    d = json.loads((GOLDEN / "run.json").read_text())
    assert not set(PAPER_KEYS) & set(d["detection"])
    det = Metrics.from_dict(d).detection
    assert det.paper_detected_before_takeover_share is None
    assert det.paper_median_takeover_lead_s is None
    assert det.median_takeover_lead_s == -1.0  # the project's figures as the file has them


def test_bootstrap_intervals_bracket_the_estimate():
    ci = evaluate(hand_made(), fpr=0.2, n_boot=200).ci
    for iv in (ci.mse, ci.mae, ci.auroc):
        assert iv.low <= iv.estimate <= iv.high, iv
    # AUROC needs B (the only episode with positives): resamples of A alone do not count.
    assert ci.mse.valid_draws == 200 and 120 < ci.auroc.valid_draws < 180


def test_a_resampled_episode_counts_as_often_as_it_is_drawn():
    # Five successes of 10 samples whose V_mc is off by 0.3, 0.2, 0.1, 0, 0: episode MSEs 0.09,
    # 0.04, 0.01, 0, 0. A resample's MSE is the mean over its draws, repeats included ({A, A, B}
    # gives 0.22 / 3, not the 0.065 of {A, B}): the same seeded draws computed here by hand give
    # the same interval, and merging repeats would give another.
    n, k = 10, 5
    label = np.tile(np.linspace(0.1, 0.5, n), k)
    per_episode = np.array([0.09, 0.04, 0.01, 0.0, 0.0])
    cols = {
        "timestamp": np.tile(np.arange(n) * 0.5, k), "source": np.array(["rollout"] * n * k),
        "v_mc": label + np.repeat(np.sqrt(per_episode), n), "p_fail": np.full(n * k, 0.1),
        "label_mc": label, "label_bin": np.ones(n * k), "mask_bin": np.ones(n * k),
    }  # fmt: skip
    eps = [EpisodeInfo(i, "rollout", "success", "val", i * n, n, 5.0) for i in range(k)]
    pred = Predictions(cols, cols["v_mc"][None], cols["p_fail"][None], eps, RANDOM, 0.5)
    ci = evaluate(pred, fpr=0.2, n_boot=300, seed=3).ci.mse
    rng = np.random.default_rng(3)
    draws = [rng.integers(0, k, k) for _ in range(300)]
    lo, hi = np.quantile([per_episode[i].mean() for i in draws], [0.025, 0.975])
    merged = np.quantile([per_episode[np.unique(i)].mean() for i in draws], [0.025, 0.975])
    assert ci.estimate == pytest.approx(0.14 / 5)
    assert (ci.low, ci.high) == pytest.approx((lo, hi))
    assert not np.allclose(merged, (lo, hi))


def test_onsets_follow_the_binary_labels_route():
    from vfjax.formats.annotations import EpisodeAnnotation, Interval

    t = np.arange(20) * 0.5
    none = np.zeros(20, bool)
    single, hil = get_config("paper-main"), get_config("paper-hil")
    assert single.labels.vbin_route == "single-point" and hil.labels.vbin_route == "intervals"
    # A failure known only by its stage: positive from k_fail = floor(2/4 * 20) = 10 (5.0 s).
    ann = EpisodeAnnotation(0, "failure", stages_done=2)
    assert mistake_segments(ann, t, none, single, 10.0, n_stages=4) == [(5.0, 10.0)]
    # A success's intervals are mistakes on the interval route only; the single point has none.
    ann = EpisodeAnnotation(0, "success", intervals=(Interval(3.0, 6.0),))
    assert mistake_segments(ann, t, none, single, 10.0, n_stages=4) == []
    assert mistake_segments(ann, t, none, hil, 10.0, n_stages=4) == [(3.0, 6.0)]
    # A failure with t_fail and an interval: the single-point route takes t_fail.
    ann = EpisodeAnnotation(0, "failure", stages_done=1, t_fail=8.0,
                            intervals=(Interval(3.0, 4.0),))  # fmt: skip
    assert mistake_segments(ann, t, none, single, 10.0, n_stages=4) == [(8.0, 10.0)]


def test_mistake_events_merge_an_interval_and_its_takeover():
    from vfjax.formats.annotations import EpisodeAnnotation, Interval

    cfg = get_config("paper-hil")
    t = np.arange(20) * 0.5
    flag = (t >= 5.0) & (t < 7.0)
    ann = EpisodeAnnotation(0, "success", intervals=(Interval(3.0, 6.0),))
    assert mistake_segments(ann, t, flag, cfg, 10.0) == [(3.0, 7.0)]
    ann = EpisodeAnnotation(0, "failure", stages_done=1, t_fail=8.0)
    assert mistake_segments(ann, t, np.zeros(20, bool), cfg, 10.0) == [(8.0, 10.0)]


CFG = override(get_config("tiny"), ["train.max_epochs=3", "train.patience=3", "train.lr=0.002"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    corpus, anns = toy_corpus()
    fs = toy_store(tmp / "store", corpus)
    data, split = build_train_data(corpus, anns, CFG, n_stages=4)
    members = stack_members([HParams.from_config(CFG, seed=s) for s in (0, 1)])
    result = fit(
        CFG, data, split, members, tmp / "run",
        assets={"store": {"url": str(tmp / "store")}, "encoder": fs.provenance()},
        log=lambda s: None,
    )  # fmt: skip
    run = load_run(tmp / "run")
    return run, fs, anns, result, tmp


def test_predictions_of_a_run_reproduce_its_validation_error(trained):
    run, fs, anns, result, _ = trained
    pred = predict(run, fs, anns, 4)
    m = evaluate(pred, n_boot=0)
    # Each member's best checkpoint, scored on the validation rows, gives back the validation
    # MSE its training history recorded: the same windows, labels and parameters.
    for k in range(2):
        assert m.members[k].mse == pytest.approx(result.best_val_mse[k], rel=1e-4)
    np.testing.assert_allclose(pred.columns["v_mc"], pred.member_v_mc.mean(0))
    np.testing.assert_allclose(pred.columns["p_fail"], pred.member_p_fail.mean(0))
    assert set(pred.columns["split"]) == {"train", "val"}
    assert m.n_members == 2 and m.episodes.evaluated == len(run.assets["split"]["val"])


def test_predictions_and_report_are_written_and_name_the_encoder(trained):
    run, fs, anns, _, tmp = trained
    pred = predict(run, fs, anns, 4)
    m = evaluate(pred, n_boot=50)
    pred.write(tmp / "out" / "predictions.parquet")
    table = pq.read_table(tmp / "out" / "predictions.parquet")
    assert set(PREDICTION_COLUMNS) | {"v_mc_m0", "p_fail_m1"} <= set(table.column_names)
    assert table.num_rows == fs.n_rows
    keys = list(zip(table["episode"].to_pylist(), table["frame_index"].to_pylist(), strict=True))
    assert keys == sorted(keys)
    report = write_report(tmp / "out", pred, m, run_dir=run.run_dir).read_text()
    assert "Encoder: toy RANDOM-INITIALISED" in report
    assert "The encoder was random-initialised" in report
    for png in ("overlays", "signatures", "pr_roc", "training"):
        assert f"({png}.png)" in report
        assert matplotlib.image.imread(tmp / "out" / f"{png}.png").ndim == 3
    pred.encoder = "dinov3-vit-l16 weights /models/vitl16 (sha256 0123456789ab...), 224 px"
    m = evaluate(pred, n_boot=0)
    report = write_report(tmp / "real", pred, m, run_dir=run.run_dir).read_text()
    assert "random-initialised" not in report and "Encoder: dinov3-vit-l16 weights" in report


def test_the_report_sets_the_model_at_initialisation_beside_the_trained_one(trained):
    # `vf eval --at-init`: the members' epoch-0 parameters are exactly what training started
    # from, and the report puts their figures and curves beside the trained ones, with the
    # clean-success reference curve on every episode panel.
    import jax

    from vfjax.eval_run import initial_params
    from vfjax.train import make_train

    run, fs, anns, _, tmp = trained
    params0 = initial_params(run)
    corpus, _ = toy_corpus()
    data, _ = build_train_data(corpus, anns, CFG, n_stages=4)
    trainer = make_train(CFG, data)
    for m, seed in enumerate((0, 1)):
        want = trainer.init(HParams.from_config(CFG, seed=seed)).params
        got = jax.tree.map(lambda x, m=m: x[m], params0)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pred, pred0 = predict(run, fs, anns, 4), predict(run, fs, anns, 4, params=params0)
    m, m0 = evaluate(pred, n_boot=0), evaluate(pred0, n_boot=0)
    assert m.value.mse < m0.value.mse  # three epochs of training did something
    extras = Extras(gamma=0.99, at_init=pred0, at_init_metrics=m0)
    report = write_report(tmp / "init", pred, m, run_dir=run.run_dir, extras=extras).read_text()
    assert "## At initialisation and trained" in report
    from vfjax.report import fmt

    assert f"| MSE of V_mc | {fmt(m0.value.mse)} | {fmt(m.value.mse)} |" in report
    assert "clean-success curve for the same length" in report
    assert matplotlib.image.imread(tmp / "init" / "overlays.png").ndim == 3


def test_the_truth_is_per_frame_even_for_a_run_that_learnt_the_outcome(trained):
    # labels.bin_target=episode trains the second head on the outcome; its detection is still
    # scored against the per-frame mistake labels, the same as any run's.
    run, fs, anns, _, _ = trained
    episode = replace(run, cfg=override(run.cfg, ["labels.bin_target=episode"]))
    a, b = predict(run, fs, anns, 4), predict(episode, fs, anns, 4)
    for col in ("label_bin", "mask_bin", "label_mc"):
        np.testing.assert_array_equal(a.columns[col], b.columns[col])
    failed = np.zeros(len(a.columns["label_bin"]), bool)
    for e in a.episodes:
        failed[e.rows] = e.outcome == "failure"
    assert np.any(a.columns["label_bin"][failed] == 1.0)  # not the outcome: good frames first


def test_the_run_split_is_kept_or_the_missing_episodes_named(trained):
    run, fs, anns, _, _ = trained
    val = run.assets["split"]["val"]
    without = {e: a for e, a in anns.items() if e != val[0]}
    with pytest.raises(ValueError, match=rf"\[{val[0]}\] have no annotation"):
        predict(run, fs, without, 4)
    # Another store: its ids mean other episodes, so every labelled one is evaluated.
    pred = predict(run, fs, without, 4, other_store=True)
    evaluated = {e.episode for e in pred.episodes if e.split == "val"}
    assert evaluated == set(without) and val[0] not in evaluated
