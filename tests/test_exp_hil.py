"""Table IV's protocol (experiments/exp_hil.py): a held-out HIL set used only for detection,
model selection on manual episodes alone, a manual-only arm that never sees a HIL episode."""

import json

import numpy as np
import pytest
from toy import toy_annotations, toy_corpus, toy_store

from experiments import exp_hil as X
from vfjax.formats.annotations import EpisodeAnnotation, Interval


def test_the_protocol_holds_out_hil_episodes_and_keeps_them_from_the_manual_arm():
    anns = {e: EpisodeAnnotation(e, "success") for e in range(20)}
    hil = {2, 5, 8, 11, 14, 17}
    val = [0, 3]
    heldout, manual_arm, hil_arm = X.protocol(anns, hil, val, heldout_fraction=0.34, seed=0)
    assert len(heldout) == 2 and set(heldout) <= hil
    assert not set(manual_arm) & hil  # the baseline never sees a HIL episode
    assert set(manual_arm) == set(range(20)) - hil
    assert set(hil_arm) == set(range(20)) - set(heldout)  # every other HIL episode trains
    assert heldout == X.protocol(anns, hil, val, 0.34, seed=0)[0]  # seeded
    with pytest.raises(SystemExit, match=r"validation episodes \[2\] are HIL episodes"):
        X.protocol(anns, hil, [2], 0.34)
    # At least one held out and at least one left to train on.
    assert len(X.protocol(anns, hil, val, 0.0)[0]) == 1
    assert len(X.protocol(anns, hil, val, 1.0)[0]) == len(hil) - 1


def test_manual_annotations_lose_only_the_hil_episodes_intervals():
    a = EpisodeAnnotation(1, "success", intervals=(Interval(1.0, 2.0, 0.3),))
    b = EpisodeAnnotation(2, "success", intervals=(Interval(4.0, 5.0),))
    out = X.without_hil_intervals({1: a, 2: b}, hil={2})
    assert out[1] == a and out[2].intervals == () and out[2].outcome == "success"


@pytest.mark.slow
def test_table_iv_under_the_papers_protocol_end_to_end(tmp_path):
    corpus, anns = toy_corpus()
    toy_store(tmp_path / "store", corpus)
    # The toy's takeover episodes (every fourth) are its HIL set: give each an annotator's
    # interval over its takeover, and one manual success a recovered mistake.
    hil = {e.episode for e in corpus.episodes if e.episode % 4 == 3}
    for e in hil:
        anns[e] = EpisodeAnnotation(e, "success", intervals=(Interval(5.0, 7.0, 0.3),))
    anns[1] = EpisodeAnnotation(1, "success", intervals=(Interval(2.0, 3.0),))
    ann_dir = toy_annotations(tmp_path / "annotations", corpus, anns)
    out = tmp_path / "exp"
    X.main([
        "--store", str(tmp_path / "store"), "--out", str(out), "--config", "tiny",
        "--annotations", str(ann_dir), "--epochs", "2", "--seq-lens", "8", "--n-boot", "0",
        "--heldout-fraction", "0.34", "--set", "labels.vbin_route=intervals",
    ])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    heldout, val = set(summary["heldout"]), set(summary["val"])
    assert set(summary["hil"]) == hil and len(heldout) == 2 and heldout <= hil
    assert not val & hil and summary["share_of"] == "hil-episodes"
    for arm in ("manual", "hil"):
        assets = json.loads((out / f"sweep-{arm}/seq_len-8/chunk-0/assets.json").read_text())
        trained = set(assets["split"]["train"])
        assert set(assets["split"]["val"]) == val
        assert not trained & heldout  # detection only
        if arm == "manual":
            assert not trained & hil  # the baseline's training rows: no HIL episode
        else:
            assert hil - heldout <= trained
        cfg = json.loads((out / f"sweep-{arm}/seq_len-8/chunk-0/config.json").read_text())
        assert cfg["train"]["takeover_share_of"] == "hil-episodes"
    # 2 manual-only + 5 manual + intervention members, each scored on the held-out episodes.
    detail = summary["detail"]
    assert [r[1] for r in detail] == ["manual only"] * 2 + ["manual + intervention"] * 5
    assert all(np.isfinite(r[6]) and np.isfinite(r[10]) for r in detail)  # AP, val MSE
    assert all(np.isfinite(r[13]) and np.isfinite(r[14]) for r in detail)  # full truth AP, AUROC
    ens = summary["ensemble"]["8"]
    assert ens["episodes"]["evaluated"] == 2 and ens["split"] == "heldout"
    assert ens["detection"]["takeovers"] == 2  # one per held-out toy HIL episode
    # The paper's held-out truth, from the interventions alone: each toy takeover (4 samples,
    # 2 s) positive from 1.5 s before it (3 samples more); the annotator's interval at 5-7 s
    # is not part of it. The full truth (the second row) scores other frames.
    assert summary["truth"].startswith("paper: intervention-derived")
    assert ens["detection"]["positive_frames"] == 2 * (4 + 3)
    full = summary["ensemble_full_truth"]["8"]["detection"]
    assert full["positive_frames"] != ens["detection"]["positive_frames"]
    # Each held-out HIL episode counted once, at its first onset: under the paper's truth its
    # takeover's start (the annotator's interval at 5 s is not part of that truth).
    per_onset = summary["onset_episodes"]
    starts = {r.episode: (r.n_rows // 2) * 0.5 for r in corpus.episodes}  # toy: takeover at n/2
    assert {o["episode"] for o in per_onset} == heldout
    assert {o["onset"] for o in per_onset} == {starts[e] for e in heldout}
    onset_summary = summary["onset_summary"]
    assert onset_summary["episodes"] == 2
    before = np.mean([o["before"] for o in per_onset])
    assert onset_summary["before_share"]["estimate"] == before
    flagged = [
        o["lead_s"] for o in per_onset if o["lead_s"] is not None and np.isfinite(o["lead_s"])
    ]
    assert onset_summary["flagged_share"]["estimate"] == len(flagged) / 2
    assert all(o["before"] == (o["lead_s"] in flagged and o["lead_s"] > 0) for o in per_onset)
    report = (out / "report.md").read_text()
    assert "Table IV, side by side" in report and "paper's count" in report
    assert "average precision, full truth (not the paper's)" in report
    assert "## Per onset episode (the deployed ensemble)" in report
    assert (out / "hil_sweep.png").stat().st_size > 0 and (out / "hil_prroc.png").stat().st_size


def test_two_encoders_runs_are_compared_paired_over_the_same_onset_episodes():
    from experiments import exp_encoder_compare as C

    def run(befores, leads, ap):
        onsets = [
            {"episode": e, "onset": 5.0, "lead_s": lead, "before": b}
            for e, (b, lead) in enumerate(zip(befores, leads, strict=True))
        ]
        interval = {"estimate": float(np.mean(befores)), "low": 0.0, "high": 1.0}
        return {
            "heldout": [0, 1, 2, 3],
            "ensemble": {"16": {"detection": {"average_precision": ap, "auroc": 0.8,
                                              "paper_detected_before_takeover_share": 0.5},
                                "ci": {"average_precision": {"low": 0.1, "high": 0.9}}}},
            "onset_episodes": onsets,
            "onset_summary": {"episodes": 4, "before_share": interval, "flagged_share": interval,
                              "median_lead_s": interval},
        }  # fmt: skip

    nan = float("nan")
    a = run([False, False, False, True], [nan, -2.0, nan, 1.0], 0.6)
    b = run([True, True, True, True], [3.0, 1.5, 0.5, 1.0], 0.7)
    text = "\n".join(C.compare({"random": a, "lite": b}))
    assert "| ensemble held-out AP | 0.600 [0.100, 0.900] | 0.700 [0.100, 0.900] |" in text
    # 3 discordant episodes, all for lite: two-sided exact p = 2 / 2^3
    assert (
        "by lite only 3, by random only 0, by both 1; difference +0.75, exact McNemar p = 0.25"
        in text
    )
    assert "| 0 | 5.0 | not flagged | +3.0 |" in text and "| 1 | 5.0 | -2.0 | +1.5 |" in text
    with pytest.raises(SystemExit, match="different episodes"):
        C.compare({"random": a, "lite": {**b, "heldout": [0, 1, 2, 9]}})
