"""The second policy A/B (experiments/exp_policy_ab2.py): its gates on a passing and a failing
set of outcomes, its tests on cases computed by hand, the pre-registration, and a miniature of
the whole pipeline (a freeze episode and an expert one, the four gate arms trained for tens of
steps, two trials each), which fails its gates and therefore trains no critic."""

import json
import math

import numpy as np
import pytest

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)

pytest.importorskip("lerobot")
pytest.importorskip("mujoco")

from features import policy_gates as G
from features.sim import closed_loop as C

T = 25  # trials per seed
POSES = [[0.01 * i, 0.5] for i in range(T)]


def _record(arm, seed, wins: int, still_on_failure: float):
    """A seed's record: the first `wins` trials succeed, the others fail after a motionless
    stretch of `still_on_failure` s."""
    trials = [{"success": i < wins, "objects": POSES[i],
               "still_after_lift_s": 0.0 if i < wins else still_on_failure} for i in range(T)]  # fmt: skip
    return {"arm": arm, "seed": seed, "trials": trials}


def _arms(wins: dict[str, int], still=6.0, seeds=8, oracle_behind_in=0):
    out = {a: [_record(a, s, w, still) for s in range(seeds)] for a, w in wins.items()}
    for s in range(oracle_behind_in):  # seeds where IWR does as well as the oracle
        out["iwr"][s] = _record("iwr", s, wins["oracle"], still)
    return out


PASSING = {"oracle": 23, "clean-only": 21, "uniform": 15, "iwr": 14}


def test_the_gates_pass_when_every_positive_control_shows():
    gate = G.evaluate_gates(_arms(PASSING))
    assert gate["passed"] and gate["failed"] == []
    assert gate["completion"] == {a: w / T for a, w in PASSING.items()}
    g3 = {c["what"]: c["value"] for c in gate["gates"]["G3"]["checks"]}
    assert g3["oracle - IWR"] == pytest.approx(9 / 25)
    # IWR's successes are a subset of the oracle's: 72 discordant pairs, all the oracle's
    assert g3["McNemar p (oracle vs IWR)"] == pytest.approx(2 * 0.5**72)
    assert g3["seeds with oracle ahead of IWR"] == 8
    assert gate["mcnemar"]["clean-only vs uniform"]["only_variant"] == 6 * 8
    # one seed of eight with IWR level is still 7 of 8
    assert G.evaluate_gates(_arms(PASSING, oracle_behind_in=1))["passed"]


def test_each_gate_fails_on_its_own_and_says_why():
    weak = G.evaluate_gates(_arms({**PASSING, "oracle": 19}))  # 76 % < 80 %
    assert (
        weak["failed"] == ["G1"]
        and "oracle completion 0.76, needs >= 0.8" in (weak["gates"]["G1"]["why"])
    )
    assert "oracle - IWR 0.2" not in weak["gates"]["G3"]["why"]  # 0.2 meets >= 0.2
    assert "seeds with oracle ahead" not in weak["gates"]["G3"]["why"]
    g2 = G.evaluate_gates(_arms({**PASSING, "uniform": 18}))  # 12 points < 15
    assert g2["failed"] == ["G2"] and "clean-only - uniform 0.12" in g2["gates"]["G2"]["why"]
    # IWR fails as often, but not by freezing: the mechanism is not shown
    moving = G.evaluate_gates(_arms(PASSING, still=1.0))
    assert moving["failed"] == ["G3"] and "motionless" in moving["gates"]["G3"]["why"]
    behind = G.evaluate_gates(_arms(PASSING, oracle_behind_in=2))  # 6 of 8 seeds
    assert behind["failed"] == ["G3"] and "6, needs >= 7 of 8" in behind["gates"]["G3"]["why"]
    assert "G3 (" in G.gate_message(behind)


def test_gate_json_is_what_lets_critic_arms_run(tmp_path):
    path = tmp_path / "gate.json"
    with pytest.raises(G.GateError, match="no gates computed"):
        G.require_passed(path)
    G.write_gate(path, G.evaluate_gates(_arms(PASSING)), "0" * 64)
    with pytest.raises(G.GateError, match="no pre-registration"):
        G.require_passed(path)
    sha = G.register(tmp_path / "prereg.json", {"seeds": [0, 1]})
    G.write_gate(path, G.evaluate_gates(_arms(PASSING, still=1.0)), sha)
    with pytest.raises(G.GateError, match=r"gate\(s\) failed: G3 .*no critic arm is trained"):
        G.require_passed(path)
    G.write_gate(path, G.evaluate_gates(_arms(PASSING)), sha)
    assert G.require_passed(path)["passed"] is True
    assert json.loads(path.read_text())["prereg_sha256"] == sha
    # passed, but under another design than the one registered beside it
    G.write_gate(path, G.evaluate_gates(_arms(PASSING)), "0" * 64)
    with pytest.raises(G.GateError, match=f"under pre-registration 0{{64}}, not .*{sha}"):
        G.require_passed(path)
    other = G.register(tmp_path / "other.json", {"seeds": [0, 2]})
    G.write_gate(path, G.evaluate_gates(_arms(PASSING)), other)
    with pytest.raises(G.GateError, match="computed under pre-registration"):
        G.require_passed(path)
    assert G.require_passed(path, tmp_path / "other.json")["passed"] is True
    path.write_text("{")
    with pytest.raises(G.GateError, match="not a gate record"):
        G.require_passed(path)


def test_unpaired_arms_are_refused():
    arms = _arms(PASSING)
    arms["uniform"][0]["trials"][3]["objects"] = [9.0, 9.0]
    with pytest.raises(ValueError, match="uniform's trials do not pair"):
        G.evaluate_gates(arms)
    with pytest.raises(ValueError, match="no trials of gate arm"):
        G.evaluate_gates({"oracle": arms["oracle"]})


def test_sign_flip_enumerates_every_flip():
    assert G.sign_flip_p(np.ones(8)) == pytest.approx(2 / 256)  # all + or all -
    assert G.sign_flip_p(np.zeros(8)) == 1.0
    # d = (3, 1): flips give |mean| 2, 1, 1, 2; observed 2 -> 2 of 4
    assert G.sign_flip_p(np.array([3.0, 1.0])) == pytest.approx(0.5)
    # seven of eight seeds ahead by 0.1, one behind by 0.1: |mean| >= 0.075 needs <= 1 minus
    assert G.sign_flip_p(np.array([0.1] * 7 + [-0.1])) == pytest.approx(18 / 256)


def test_holm_steps_down():
    adj = G.holm({"a": 0.01, "b": 0.04, "c": 0.03})
    assert adj == pytest.approx({"a": 0.03, "c": 0.06, "b": 0.06})  # 3p, 2p, max(., 1p)
    assert G.holm({"a": 0.6, "b": 0.7}) == {"a": 1.0, "b": 1.0}


def test_exact_intervals():
    from scipy.stats import binomtest

    for k, n in ((0, 10), (3, 10), (37, 39), (10, 10)):
        ref = binomtest(k, n).proportion_ci(method="exact")
        assert G.clopper_pearson(k, n) == pytest.approx((ref.low, ref.high), abs=1e-7)
    # 37 : 2 discordant of 100 pairs: the difference is 0.35 and its interval
    lo, hi = G.paired_interval(37, 2, 100)
    ref = binomtest(37, 39).proportion_ci(method="exact")
    assert (lo, hi) == pytest.approx((0.39 * (2 * ref.low - 1), 0.39 * (2 * ref.high - 1)))
    assert lo < 0.35 < hi


def test_compare_counts_a_win_only_when_both_tests_agree():
    strong = G.compare(_arms(PASSING)["oracle"], _arms(PASSING)["iwr"])
    assert strong["win"] and strong["difference"] == pytest.approx(9 / 25)
    assert strong["sign_flip_p"] == pytest.approx(2 / 256)
    assert strong["per_seed"][0] == [23, 14]
    # one seed only: McNemar sees 9 : 0 (p = 0.004), the sign-flip test cannot go below 1
    one = G.compare(_arms(PASSING, seeds=1)["oracle"], _arms(PASSING, seeds=1)["iwr"])
    assert one["mcnemar"]["p"] < 0.01 and one["sign_flip_p"] == 1.0 and not one["win"]


def test_the_reports_tests_holm_the_secondary_arms_and_place_them_beside_the_oracle():
    from experiments import exp_policy_ab2 as X

    wins = {"iwr": 14, "oracle": 23, "vf-mask": 20, "soft": 15, "awr": 14, "oracle-late50": 18}
    results, rows = X.tests(_arms(wins))
    assert set(results) == set(G.SCORED_ARMS) and results["vf-mask"]["holm_p"] is None
    # discordant pairs all the variant's: 8 (w - 14) of them, p = 2^(1 - d); awr ties (p = 1)
    p = {a: 2.0 ** (1 - 8 * (wins[a] - 14)) if wins[a] > 14 else 1.0 for a in X.SECONDARY}
    assert p["soft"] == 2**-7 and p["oracle-late50"] == 2**-31
    # Holm: oracle-late50 (smallest) x3, soft x2, awr x1 (and at least the one before)
    want = {"oracle-late50": 3 * p["oracle-late50"], "soft": 2 * p["soft"], "awr": 1.0}
    assert {a: results[a]["holm_p"] for a in X.SECONDARY} == pytest.approx(want)
    assert results["vf-mask"]["win"] and results["vf-mask"]["difference"] == pytest.approx(6 / 25)
    assert [r[0] for r in rows] == [*G.SCORED_ARMS, "oracle (gate arm)"]
    ref = rows[-1]
    assert ref[3] == pytest.approx(9 / 25) and ref[5] == "72/0" and ref[-1] == "reference"
    lo, hi = G.paired_interval(72, 0, 200)
    assert ref[4] == f"[{lo:.3f}, {hi:.3f}]" and hi == pytest.approx(72 / 200)


def test_the_preregistration_is_fixed_once_written(tmp_path):
    path = tmp_path / "prereg.json"
    sha = G.register(path, {"seeds": [0, 1], "steps": 6000})
    import hashlib

    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    assert G.register(path, {"steps": 6000, "seeds": [0, 1]}) == sha  # the same design
    with pytest.raises(ValueError, match="fields steps"):
        G.register(path, {"seeds": [0, 1], "steps": 10000})


def test_force_keeps_a_registered_runs_records_and_deletes_anything_else(tmp_path):
    from experiments import exp_policy_ab2 as X

    scratch = tmp_path / "scratch"
    (scratch / "data").mkdir(parents=True)
    assert X.clear_out(scratch) is None and not scratch.exists()
    for record in X.RECORDS:  # each record alone is enough to keep the run
        out = tmp_path / record.split(".")[0]
        out.mkdir()
        (out / record).write_text("{}")
        aside = X.clear_out(out)
        assert not out.exists() and (aside / record).read_text() == "{}"
        assert aside.name.startswith(f"{out.name}.superseded-")
    out = tmp_path / "again"  # a second --force in the same second keeps both
    names = set()
    for _ in range(2):
        out.mkdir()
        (out / "gate.json").write_text("{}")
        names.add(X.clear_out(out).name)
    assert len(names) == 2


def test_a_registered_run_follows_its_pilot_only_on_its_data_and_apart_from_its_poses(
    tmp_path, capsys
):
    from experiments import exp_policy_ab2 as X

    base = ["--out", str(tmp_path / "ab2")]
    args = X.parse(base)
    # as run_pilot records it: its seeds, its pose stream (the trial seed + 1000), its design
    pilot = {"seeds": [100, 101], "trial_seed": 3026, "chosen_steps": 6000,
             "design": {k: getattr(args, k) for k in X.PILOT_SHARED}}  # fmt: skip
    assert X.pilot_conflicts(pilot, args) == []
    assert X.pilot_conflicts(pilot, X.parse([*base, "--post-episodes", "40", "--fps", "5"])) == [
        "--post-episodes 36 in the pilot, 40 here", "--fps 10 in the pilot, 5 here"
    ]  # fmt: skip
    assert X.pilot_conflicts(pilot, X.parse([*base, "--trial-seed", "3026"])) == [
        "the pose stream (--trial-seed 3026) is the pilot's"
    ]
    assert X.pilot_conflicts(pilot, X.parse([*base, "--seeds", "0", "101", "100"])) == [
        "policy seed(s) 100, 101 are the pilot's"
    ]
    assert X.pilot_conflicts({k: v for k, v in pilot.items() if k != "design"}, args) == [
        "the pilot records no design"
    ]
    # the script refuses to register after a pilot run on other data, before any step
    (tmp_path / "ab2").mkdir()
    (tmp_path / "ab2" / "pilot.json").write_text(json.dumps(pilot))
    with pytest.raises(SystemExit) as e:
        X.main([*base, "--post-mix", "freeze=1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "may not follow the pilot: --post-mix freeze=2,expert=1" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "ab2" / "prereg.json").exists()
    # nor does a second pilot on other settings (it would reuse the first one's data and trials)
    for other in (["--post-mix", "freeze=1"], ["--trial-seed", "7"]):
        with pytest.raises(SystemExit) as e:
            X.main([*base, *other, "--pilot"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and "a pilot with other settings ran here" in err
    assert "--trial-seed 2026 in the pilot, 7 here" in err
    # a mix vf sim would refuse is refused before anything is registered
    with pytest.raises(SystemExit) as e:
        X.main(["--out", str(tmp_path / "mix"), "--post-mix", "freeze=2,frozen=1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--post-mix: bad mix entry 'frozen=1'" in err
    assert not (tmp_path / "mix").exists()


def test_still_after_the_lift():
    q = np.zeros((30, 12))
    q[:10] = np.arange(10)[:, None] * 0.01  # moving until frame 9, then still
    q[10:20] = 0.09
    q[20:] = 0.5  # a jump from frame 19 to 20, then still again
    # steps 9 -> 10 .. 18 -> 19 still (10 steps, 1.0 s), 20 -> 21 .. 28 -> 29 (9 steps)
    assert C.still_after(list(q), 0.5, 0.1) == pytest.approx(1.0)
    assert C.still_after(list(q), 2.0, 0.1) == pytest.approx(0.9)
    assert C.still_after(list(q), 2.05, 0.1) == pytest.approx(0.8)  # from frame 21 on
    q[25, 3] += 1.5e-3  # below STILL_RAD: still still
    assert C.still_after(list(q), 2.0, 0.1) == pytest.approx(0.9)
    assert C.still_after(list(q), None, 0.1) == 0.0


@pytest.mark.slow  # about 40 s on the loaded 2-core machine, mostly simulating and rendering
@pytest.mark.torch
def test_a_miniature_ab2_stops_at_its_gates(tmp_path, capsys):
    from experiments import exp_policy_ab2 as X

    out = tmp_path / "ab2"
    argv = ["--out", str(out), "--post-episodes", "2", "--data-seed", "2", "--seeds", "0", "1",
            "--trials", "2", "--max-s", "3", "--policy-steps", "20", "--height", "32",
            "--width", "40", "--fps", "5", "--vcodec", "h264", "--jobs", "1",
            "--sim-workers", "1"]  # fmt: skip
    report = X.main(argv)
    text = report.read_text()
    prereg = json.loads((out / "prereg.json").read_text())
    assert prereg["design"]["policy_steps"] == 20 and prereg["gate_arms"] == list(G.GATE_ARMS)
    import hashlib

    sha = hashlib.sha256((out / "prereg.json").read_bytes()).hexdigest()
    assert sha in text

    # Twenty steps make no competent policy: G1 fails, so no critic, no critic arm.
    gate = json.loads((out / "gate.json").read_text())
    assert not gate["passed"] and "G1" in gate["failed"] and gate["prereg_sha256"] == sha
    assert "oracle completion 0, needs >= 0.8" in gate["gates"]["G1"]["why"]
    assert "The gates failed: no critic was trained" in text and "G1 (" in text
    assert not (out / "critic").exists() and not (out / "data" / "critic").exists()
    names = sorted(p.name for p in (out / "trials").glob("*.json"))
    assert names == sorted(f"{a}-seed{s}.json" for a in G.GATE_ARMS for s in (0, 1))
    with pytest.raises(G.GateError, match="G1"):  # the critic's step refuses to start
        X.scored(X.parse(argv), None, None, {}, {}, None, None, None)
    assert not (out / "critic").exists() and not (out / "stores").exists()

    # Paired: every policy ran the registered pose stream.
    expected = C.initial_conditions(X.TASK, 2, 2026).round(6).tolist()
    for p in (out / "trials").glob("*.json"):
        assert [t["objects"] for t in json.loads(p.read_text())["trials"]] == expected

    # The gate arms' weights: the oracle is 0 exactly on the frozen frames, clean-only on
    # every frame of the takeover episode, IWR 9 on the takeover frames and 1 elsewhere.
    import pyarrow.parquet as pq

    from experiments import exp_policy_ab as V1

    frames = V1.frame_table(out / "data" / "post-state")
    masks = V1.truth_masks(out / "data" / "post", frames)
    fm = X.freeze_masks(out / "data" / "post", frames)
    w = {a: pq.read_table(out / "weights" / f"{a}.parquet")["weight"].to_numpy()
         for a in (*G.GATE_ARMS, "oracle-late50")}  # fmt: skip
    sim = C.read_sim_record(out / "data" / "post")
    (ep,) = [r for r in sim["episodes"] if r["kind"] == "freeze"]
    (m,) = ep["mistakes"]
    n_frozen = round(m["takeover"][0] * 5) - math.floor(m["start_s"] * 5)  # at 5 frames/s
    assert fm["freeze"].sum() == n_frozen and np.array_equal(fm["freeze"], masks["bad"])
    assert np.array_equal(w["oracle"] == 0, fm["freeze"])
    assert np.array_equal(w["oracle-late50"] == 0, fm["late"])
    assert 0.4 * n_frozen <= fm["late"].sum() <= 0.6 * n_frozen + 1
    assert np.all(fm["freeze"][fm["late"]])
    hil = frames["episode_index"] == ep["episode"]
    assert np.array_equal(w["clean-only"] == 0, hil)
    assert np.all(w["iwr"][masks["takeover"]] == 9) and np.all(w["iwr"][~masks["takeover"]] == 1)
    for arm in ("uniform", "iwr"):  # the batch's effective size under the arm's weights
        rec = json.loads((out / "trials" / f"{arm}-seed0.json").read_text())
        ess = 64 * w[arm].sum() ** 2 / (len(w[arm]) * (w[arm] ** 2).sum())
        assert rec["batch_ess"] == pytest.approx(ess) and (ess == 64) == (arm == "uniform")

    # A second invocation reuses every step; a changed design is refused with exit 2.
    X.main(argv)
    with pytest.raises(SystemExit) as e:
        k = argv.index("--policy-steps")
        X.main([*argv[: k + 1], "30", *argv[k + 2 :]])
    assert e.value.code == 2
    assert "registers a different design (fields design, policy_size)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # the pilot may only come before registration
        X.main([*argv, "--pilot"])
    assert e.value.code == 2 and "the pilot comes before registration" in capsys.readouterr().err
    assert "No pilot was run." in text and (out / "ab.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.long  # several CPU-minutes (vf sim, extract, train, eval, weights): make test-long
@pytest.mark.torch
def test_once_the_gates_pass_the_critic_arms_are_trained_and_tested(tmp_path):
    """The steps after the gates, on the miniature's data: a gate.json that passed (from the
    passing outcomes above; no policy here is competent) lets the critic and its arms run."""
    import hashlib

    from experiments import exp_policy_ab as V1
    from experiments import exp_policy_ab2 as X

    out = tmp_path / "ab2"
    argv = ["--out", str(out), "--post-episodes", "2", "--data-seed", "2", "--seeds", "0",
            "--trials", "2", "--max-s", "3", "--policy-steps", "20", "--height", "32",
            "--width", "40", "--vcodec", "h264", "--jobs", "1", "--sim-workers", "1",
            "--critic-episodes", "4", "--critic-epochs", "2"]  # fmt: skip
    X.main(argv)  # the gates fail: nothing of the critic yet
    assert not (out / "critic").exists()
    sha = hashlib.sha256((out / "prereg.json").read_bytes()).hexdigest()
    G.write_gate(out / "gate.json", G.evaluate_gates(_arms(PASSING)), sha)
    args = X.parse(argv)
    steps = V1.Steps(out)
    data = X.make_data(args, steps)
    frames = V1.frame_table(data["state"])
    masks = V1.truth_masks(data["post"], frames)
    fmasks = X.freeze_masks(data["post"], frames)
    sidecars = X.gate_weights(args, frames, masks, fmasks)
    records = {a: [json.loads((out / "trials" / f"{a}-seed0.json").read_text())]
               for a in G.GATE_ARMS}  # fmt: skip
    objects = C.initial_conditions(X.TASK, 2, 2026)
    results, rows, recall = X.scored(args, steps, data, sidecars, records, objects, masks, fmasks)
    assert set(results) == set(G.SCORED_ARMS) and len(rows) == len(G.SCORED_ARMS) + 1
    assert results["vf-mask"]["holm_p"] is None
    assert all(0 <= results[a]["holm_p"] <= 1 for a in X.SECONDARY)
    import pyarrow.parquet as pq

    for s in X.VF_SCHEMES:
        side = pq.read_table(out / "weights" / f"{s}.parquet")
        assert side["index"].to_numpy().tolist() == frames["index"].tolist()
    assert all(0 <= recall[k] <= 1 for k in ("freeze", "bad"))
    for a in G.SCORED_ARMS:
        rec = json.loads((out / "trials" / f"{a}-seed0.json").read_text())
        assert [t["objects"] for t in rec["trials"]] == objects.round(6).tolist()
    sim = C.read_sim_record(out / "data" / "critic")
    assert set(sim["mix"]) >= {"freeze"}
    assert (out / "rollouts.png").stat().st_size > 0  # one rollout per arm, the critic's p_fail
