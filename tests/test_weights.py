"""Per-frame policy-training weights: the four schemes, the causal hold, p_eff, the sidecar."""

import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from toy import CRITIC_LENGTHS as LENGTHS
from toy import CRITIC_STRIDE as STRIDE
from toy import critic_answers, write_predictions

from vfjax import sidecar as S
from vfjax import weights as W
from vfjax.formats import predictions as F
from vfjax.formats.lerobot import read_frame_table

P = W.WeightParams()


# ------------------------------------------------------------------------ the pure schemes


def _episode():
    """10 frames, takeover on 6-7, V_bin crossing 0.5 on the autonomous frames."""
    flag = np.zeros(10, bool)
    flag[6:8] = True
    v_bin = np.array([0.9, 0.6, 0.5, 0.49, 0.2, 0.0, 0.1, 0.3, 0.7, 1.0])
    v_mc = np.linspace(0.1, 0.6, 10)
    return flag, v_mc, v_bin


def test_takeover_frames_at_9_and_takeover_free_episodes_at_1():
    flag, v_mc, v_bin = _episode()
    for scheme in W.SCHEMES:
        p = W.WeightParams(scheme=scheme)
        w = W.weights(flag, v_mc, v_bin, p, fps=10.0)
        assert np.all(w[flag] == 9.0), scheme
        free = W.weights(np.zeros(10, bool), v_mc, v_bin, p, fps=10.0)
        np.testing.assert_array_equal(free, np.ones(10), err_msg=scheme)
    np.testing.assert_array_equal(W.iwr(flag), np.where(flag, 9.0, 1.0))


def test_vf_mask_zeros_exactly_where_v_bin_below_threshold():
    flag, _, v_bin = _episode()
    w = W.vf_mask(flag, v_bin)
    expected = np.where(flag, 9.0, np.where(v_bin < 0.5, 0.0, 1.0))
    np.testing.assert_array_equal(w, expected)
    assert w[2] == 1.0 and w[3] == 0.0  # 0.5 is kept, 0.49 is masked
    w = W.vf_mask(flag, v_bin, W.WeightParams(v_bin_threshold=0.25))
    np.testing.assert_array_equal(w[~flag] == 0, (v_bin < 0.25)[~flag])


def test_soft_ramps_to_the_floor():
    flag, _, v_bin = _episode()
    w = W.soft(flag, v_bin)
    np.testing.assert_allclose(w[~flag], 0.1 + 0.9 * v_bin[~flag])
    assert w[5] == pytest.approx(0.1)  # V_bin = 0: the floor, not zero


def test_awr_flat_is_one_and_clips_at_both_ends():
    n = 120
    flag = np.zeros(n, bool)
    flag[100:105] = True
    flat = np.full(n, 0.4)
    w = W.awr(flag, flat, fps=30.0)  # the paper's 1.67 s at its 30 fps: 50 frames
    np.testing.assert_array_equal(w[~flag], 1.0)
    # a value that jumps 0 -> 1 at frame 60: A = +1 on frames 10..59 (exp(1/0.3) = 28 -> 9)
    step = np.where(np.arange(n) < 60, 0.0, 1.0)
    a = W.advantage(step, 50)
    assert a[9] == 0.0 and a[10] == 1.0 and a[59] == 1.0 and a[60] == 0.0
    w = W.awr(flag, step, fps=30.0)
    assert np.all(w[10:60] == 9.0)
    # and one that drops 1 -> 0: exp(-1/0.3) = 0.036 -> 0.1
    w = W.awr(flag, 1.0 - step, fps=30.0)
    assert np.all(w[10:60] == pytest.approx(0.1))
    # in between, exp(A / beta) exactly; beta and H_A are parameters
    ramp = np.linspace(0.0, 0.3, n)
    p = W.WeightParams(horizon=10, awr_beta=0.5)
    w = W.awr(flag, ramp, p)
    a = W.advantage(ramp, 10)
    np.testing.assert_allclose(w[:90], np.exp(a[:90] / 0.5))


def test_advantage_clamps_at_the_last_frame_and_never_crosses_episodes():
    v = np.arange(10, dtype=float)
    np.testing.assert_array_equal(W.advantage(v, 3), [3, 3, 3, 3, 3, 3, 3, 2, 1, 0])
    ep = np.array([0] * 5 + [1] * 5)
    np.testing.assert_array_equal(W.advantage(v, 3, ep), [3, 3, 2, 1, 0, 3, 3, 2, 1, 0])
    # many episodes at once = each episode alone
    flag = np.zeros(10, bool)
    flag[7] = True
    v_mc = np.array([0.1, 0.5, 0.2, 0.9, 0.3, 0.2, 0.8, 0.1, 0.6, 0.4])
    both = W.awr(flag, v_mc, W.WeightParams(horizon=2), ep)
    one = W.awr(flag[:5], v_mc[:5], W.WeightParams(horizon=2))
    two = W.awr(flag[5:], v_mc[5:], W.WeightParams(horizon=2))
    np.testing.assert_array_equal(both, np.concatenate([one, two]))
    assert np.all(one == 1.0)  # episode 0 has no takeover


def test_all_episodes_applies_the_critic_weight_everywhere():
    v_bin = np.array([0.9, 0.2, 0.8])
    w = W.vf_mask(np.zeros(3, bool), v_bin, W.WeightParams(all_episodes=True))
    np.testing.assert_array_equal(w, [1.0, 0.0, 1.0])


def test_causal_hold():
    samples = np.array([2, 7, 12])
    frames = np.arange(15)
    held = W.hold(samples, np.array([0.1, 0.2, 0.3]), frames)
    expected = [0.1] * 7 + [0.2] * 5 + [0.3] * 3  # frames 0-1 take the first sample
    np.testing.assert_array_equal(held, expected)


def test_join_holds_within_each_episode():
    # two episodes of 6 frames (global index 100..111); the critic's first answer in episode 1
    # comes at frame 2, so its frames 0-1 take it rather than episode 0's last answer
    ep, fi = np.repeat([0, 1], 6), np.tile(np.arange(6), 2)
    frames = {"index": 100 + np.arange(12), "episode_index": ep, "frame_index": fi,
              "timestamp": fi / 10, "takeover": np.zeros(12, bool)}  # fmt: skip
    rows = [(0, 0, 0.1), (0, 3, 0.2), (1, 2, 0.7), (1, 5, 0.8)]
    e, k, v = (np.array(c) for c in zip(*rows, strict=True))
    preds = {"dataset": np.zeros(4, np.int64), "episode_index": e, "frame_index": k,
             "index": 100 + 6 * e + k, "takeover": np.zeros(4, bool), "v_mc": v,
             "v_bin": 1 - v}  # fmt: skip
    j = S.join(frames, preds, 0, "p")
    np.testing.assert_allclose(j.v_mc, [0.1] * 3 + [0.2] * 3 + [0.7] * 5 + [0.8])
    assert j.missing == [] and j.covered.all()
    one = {k: v[:2] for k, v in preds.items()}  # episode 1 without predictions
    j = S.join(frames, one, 0, "p")
    assert j.missing == [1] and np.isnan(j.v_mc[6:]).all()


def test_p_eff_and_summary_by_hand():
    # episode 0: 10 takeover-free frames (w 1); episode 1: 10 frames, 2 takeover (w 9),
    # 8 autonomous of which 3 have V_bin < 0.5 (w 0) -> weight mass 10 + 18 + 5
    ep = np.repeat([0, 1], 10)
    flag = np.zeros(20, bool)
    flag[[14, 15]] = True
    v_bin = np.full(20, 0.9)
    v_bin[[0, 1, 10, 11, 12]] = 0.1  # 0 and 1 are in the takeover-free episode: not masked
    p = W.WeightParams(scheme="vf-mask")
    w = W.weights(flag, np.zeros(20), v_bin, p, ep)
    assert W.p_eff(w, flag) == pytest.approx(18 / 33)
    s = W.summarize(w, flag, p, ep)
    assert s["p_eff"] == pytest.approx(18 / 33)
    assert s["p_eff_iwr"] == pytest.approx(18 / 36)
    assert (s["n_episodes"], s["n_takeover_episodes"], s["n_takeover_frames"]) == (2, 1, 2)
    assert s["n_autonomous_frames"] == 8 and s["masked_share"] == pytest.approx(3 / 8)
    assert s["autonomous_weight"] == {"median": 1.0, "min": 0.0, "max": 1.0, "mean": 5 / 8}


def test_a_sidecar_is_renamed_into_place_after_its_summary(tmp_path, monkeypatch):
    """The parquet (what readers join on, and what says the sidecar is there) appears last,
    once its summary.json is in place and whole, with nothing left to write between the two
    renames: a kill trial of `vf weights` once found the parquet alone, killed in the fsync of
    the summary written after it."""
    import os

    n = 6
    columns = {f.name: np.zeros(n, f.type.to_pandas_dtype()) for f in F.SIDECAR_SCHEMA}
    columns["index"] = np.arange(n)
    summary = {"scheme": "awr", "p_eff": 0.5}
    out = tmp_path / "w.parquet"
    renames, real = [], os.replace

    def replace(src, dst):
        here = {p.name: p.stat().st_size for p in tmp_path.iterdir()}
        renames.append((Path(dst).name, here))
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    assert F.write_sidecar(columns, summary, out) == F.summary_path(out)
    monkeypatch.undo()
    assert [name for name, _ in renames] == ["w.summary.json", "w.parquet"]
    # both written whole before the first rename: the second only renames
    assert set(renames[0][1]) == {"w.summary.json.tmp", "w.parquet.tmp"}
    assert renames[1][1]["w.summary.json"] == F.summary_path(out).stat().st_size
    assert renames[1][1]["w.parquet.tmp"] == out.stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.parquet", "w.summary.json"]
    assert json.loads(F.summary_path(out).read_text()) == summary == F.read_sidecar_summary(out)
    assert pq.read_table(out).column("index").to_pylist() == list(range(n))


def test_params_are_checked():
    with pytest.raises(ValueError, match="did you mean 'vf-mask'"):
        W.WeightParams(scheme="vfmask")
    with pytest.raises(ValueError, match="beta"):
        W.WeightParams(awr_beta=0)
    with pytest.raises(ValueError, match="horizon"):
        W.WeightParams(horizon=0)


def test_registry_one_signature_and_its_names():
    flag, v_mc, v_bin = _episode()
    ep = np.zeros(10, np.int64)
    assert W.SCHEMES == tuple(W.SCHEME_FNS) == ("iwr", "vf-mask", "soft", "awr")
    public = {
        "iwr": lambda p: W.iwr(flag, p, ep),
        "vf-mask": lambda p: W.vf_mask(flag, v_bin, p, ep),
        "soft": lambda p: W.soft(flag, v_bin, p, ep),
        "awr": lambda p: W.awr(flag, v_mc, p, ep),
    }
    for name, fn in W.SCHEME_FNS.items():
        p = W.WeightParams(scheme=name, horizon=3)
        np.testing.assert_array_equal(fn(flag, v_mc, v_bin, p, ep), public[name](p))
        np.testing.assert_array_equal(W.weights(flag, v_mc, v_bin, p, ep), public[name](p))
    with pytest.raises(W.WeightsError, match="did you mean 'soft'"):
        W.scheme_fn("sof")


def test_cli_options_are_the_params_fields():
    """Every WeightParams field is a `vf weights` option with the field's default (written in
    the command, since typer needs it when `vf` starts, and that imports no numpy)."""
    import typer

    from vfjax.cli.weights import weights

    app = typer.Typer()
    app.command()(weights)
    options = {p.name: p for p in typer.main.get_command(app).params}
    for f in dataclasses.fields(W.WeightParams):
        opt = options[f.name]
        if f.name != "scheme":  # the command asks for the scheme: no default
            assert opt.default == f.default and not opt.required, f.name
    assert all(name in options["scheme"].help for name in W.SCHEMES)


def test_which_store_dataset(tmp_path):
    preds = {"dataset": np.array([0, 0, 1, 1])}
    mine, other = tmp_path / "mine", tmp_path / "other"
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(W.WeightsError, match="pass --dataset-index"):
        S.resolve_dataset(preds, mine, run)
    sources = [{"root": str(other)}, {"root": str(mine)}]
    (run / "config.json").write_text(json.dumps({"name": "run"}))
    (run / "assets.json").write_text(json.dumps({"store": {"meta": {"sources": sources}}}))
    assert S.resolve_dataset(preds, mine, run) == 1
    assert S.resolve_dataset({"dataset": np.array([3, 3])}, mine, None) == 3


# --------------------------------------------------------------- against a real dataset

# The critic and its predictions: tests/toy.py (CRITIC_STRIDE, critic_answers, write_predictions).


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny

    base = tmp_path_factory.mktemp("weights")
    root = tiny.write_v30(base / "ds", lengths=LENGTHS, cameras=("cam_high",), size=(16, 16))
    run = base / "run"
    write_predictions(run / "eval" / "predictions.parquet", LENGTHS, tiny.takeover)
    return root, run, tiny


def _frames_of(root: Path) -> pa.Table:
    files = sorted((root / "data").rglob("*.parquet"))
    return pa.concat_tables(
        pq.read_table(f, columns=["index", "episode_index", "frame_index"]) for f in files
    )


def test_progress_file_is_what_lerobots_rabc_reads(v30, tmp_path):
    torch = pytest.importorskip("torch")
    from lerobot.utils.rabc import RABCWeights
    from typer.testing import CliRunner

    from vfjax.cli import app
    from vfjax.formats.predictions import read_progress_provenance

    root, run, _ = v30
    out = tmp_path / "valueformer_progress.parquet"
    res = CliRunner().invoke(app, ["progress", str(run), "--dataset", str(root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"--use_rabc=true --rabc_progress_path={out}" in res.stdout
    table = pq.read_table(out).to_pydict()
    assert table["index"] == _frames_of(root).column("index").to_pylist()  # every frame
    e, k = np.asarray(table["episode_index"]), np.asarray(table["frame_index"])
    last = np.asarray(
        [(LENGTHS[i] - 1) // STRIDE * STRIDE for i in e]
    )  # each episode's last answer
    np.testing.assert_allclose(
        table["progress_sparse"], critic_answers(e, k // STRIDE * STRIDE)[0], rtol=1e-6
    )
    np.testing.assert_allclose(
        table["progress_dense"], critic_answers(e, np.minimum(k, last))[0], rtol=1e-6
    )
    provenance = read_progress_provenance(out)
    assert provenance["columns"]["progress_sparse"].startswith("the last answer")
    assert provenance["format"] == "vfjax-progress" and provenance["format_version"] == 1
    # the key LeRobot's scoring scripts read (compute_rabc_weights.get_reward_model_path_from_
    # parquet, which needs the sarm extra to import): the predictions file, no run config here
    meta = pq.read_schema(out).metadata
    assert meta[b"reward_model_path"].decode() == str(
        (run / "eval" / "predictions.parquet").resolve()
    )
    assert provenance["reward_model_path"] == meta[b"reward_model_path"].decode()
    # LeRobot's own reader: V_mc rises 0.01 a frame, so a chunk of 5 frames ahead gains 0.05,
    # above RA-BC's kappa 0.01: weight 1 at every frame well inside an episode, either head.
    inside = [i for i, (ep, fr) in enumerate(zip(e, k, strict=True)) if ep == 2 and fr < 25]
    for head in ("sparse", "dense"):
        rabc = RABCWeights(out, chunk_size=5, head_mode=head, device=torch.device("cpu"))
        assert rabc.get_stats()["num_frames"] == len(table["index"])
        w, stats = rabc.compute_batch_weights({"index": torch.tensor(inside)})
        assert stats["num_full_weight"] == len(inside) and w.shape == (len(inside),)
        np.testing.assert_allclose(w.sum().item(), len(inside), rtol=1e-5)


def test_cli_sidecar_joins_the_dataset_one_to_one(v30, vf_exe, tmp_path):
    root, run, tiny = v30
    out = tmp_path / "w.parquet"
    cmd = [vf_exe, "weights", str(run), "--dataset", str(root), "--scheme", "vf-mask"]
    r = subprocess.run(
        [*cmd, "--out", str(out), "--plot-episode", "1"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert "p_eff" in r.stdout
    side = pq.read_table(out)
    assert side.column_names[:3] == ["index", "episode_index", "frame_index"]
    assert {"v_mc", "p_fail", "advantage", "weight"} <= set(side.column_names)
    frames = _frames_of(root)
    assert side.num_rows == frames.num_rows == sum(LENGTHS)
    joined = frames.join(side, "index", join_type="inner", right_suffix="_w")
    assert joined.num_rows == frames.num_rows  # one sidecar row per frame, none extra
    for key in ("episode_index", "frame_index"):
        assert joined[key].to_pylist() == joined[key + "_w"].to_pylist()

    # every frame's weight from the causal hold of the 2 Hz critic, by hand
    d = side.to_pydict()
    for i, e, k, w, vm, pf in zip(
        d["index"], d["episode_index"], d["frame_index"], d["weight"], d["v_mc"], d["p_fail"],
        strict=True,
    ):  # fmt: skip
        held = (k // STRIDE) * STRIDE
        v_mc, v_bin = critic_answers(e, np.array([held]))
        assert vm == pytest.approx(v_mc[0]) and pf == pytest.approx(1 - v_bin[0])
        if tiny.takeover(e, k):
            assert w == 9.0
        elif e == 1:
            assert w == (0.0 if 5 <= k < 15 else 1.0), (i, k)  # samples 5 and 10 are flagged
        else:
            assert w == 1.0
    summary = json.loads(F.summary_path(out).read_text())
    assert summary == json.loads(pq.read_schema(out).metadata[F.METADATA_KEY])
    # episode 1: 12 autonomous frames (0-11), of which 5-11 held from flagged samples
    assert summary["n_autonomous_frames"] == 12
    assert summary["masked_share"] == pytest.approx(7 / 12)
    assert summary["p_eff"] == pytest.approx(18 * 9 / (18 * 9 + 5 + 20 + 40))
    assert (tmp_path / "w.episode_1.png").stat().st_size > 10_000
    # the written file refuses to be overwritten
    r = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "--force" in r.stderr


def test_awr_looks_ahead_the_papers_time_at_every_frame_rate(v30):
    # The paper: 50 frames at its 30 fps, 1.67 s; at 10 fps that is 17 frames, not 50 (5 s).
    assert W.WeightParams().horizon_s == pytest.approx(50 / 30)
    assert W.WeightParams().at_fps(30.0).horizon == 50
    at10 = W.WeightParams().at_fps(10.0)
    assert at10.horizon == 17 and at10.horizon_s == pytest.approx(1.7)
    assert W.WeightParams(horizon_s=0.05).at_fps(10.0).horizon == 1  # never less than a frame
    assert W.WeightParams(horizon=7).at_fps(10.0).horizon == 7  # frames given: they stay
    flag, v_mc, _ = _episode()
    np.testing.assert_array_equal(
        W.awr(flag, v_mc, fps=2.0), W.awr(flag, v_mc, W.WeightParams(horizon=3))
    )
    with pytest.raises(W.WeightsError, match="frame rate"):  # seconds, and no rate to turn them
        W.awr(flag, v_mc)
    # The sidecar of a dataset converts at the dataset's fps and records both figures.
    root, run, _ = v30
    frames = read_frame_table(root)
    joined = S.join(frames, F.read_predictions(run / "eval" / "predictions.parquet"), 0, "p")
    side = S.build_sidecar(joined, W.WeightParams(scheme="awr"))
    fps = frames["fps"]
    want = max(1, round(50 / 30 * fps))
    assert side.summary["params"]["horizon"] == want
    assert side.summary["params"]["horizon_s"] == pytest.approx(want / fps)
    ep, v = side.columns["episode_index"], np.asarray(side.columns["v_mc"], np.float64)
    for e, n in enumerate(LENGTHS):
        ve = v[ep == e]
        expected = ve[np.minimum(np.arange(n) + want, n - 1)] - ve
        np.testing.assert_allclose(side.columns["advantage"][ep == e], expected, atol=1e-6)


def test_awr_sidecar_advantage_in_dataset_frames(v30):
    root, run, _ = v30
    frames = read_frame_table(root)
    preds = F.read_predictions(run / "eval" / "predictions.parquet")
    joined = S.join(frames, preds, 0, "predictions")
    side = S.build_sidecar(joined, W.WeightParams(scheme="awr", horizon=7)).table.to_pydict()
    ep = np.asarray(side["episode_index"])
    v = np.asarray(side["v_mc"], np.float64)
    a = np.asarray(side["advantage"])
    for e, n in enumerate(LENGTHS):
        ve = v[ep == e]
        expected = ve[np.minimum(np.arange(n) + 7, n - 1)] - ve  # 7 frames, not 7 samples
        np.testing.assert_allclose(a[ep == e], expected, atol=1e-6)
    w = np.asarray(side["weight"])
    assert np.all(w[ep != 1] == 1.0)


def test_missing_episodes_are_named_or_filled(v30, tmp_path):
    from typer.testing import CliRunner

    from vfjax.cli import app

    root, _, tiny = v30
    preds = write_predictions(tmp_path / "p.parquet", LENGTHS, tiny.takeover, skip=(1, 2))
    out = tmp_path / "w.parquet"
    args = ["weights", str(preds), "--dataset", str(root), "--scheme", "soft", "--out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2
    assert "2 episode(s) of the dataset have no predictions: 1, 2" in r.output
    r = CliRunner().invoke(app, [*args, "--fill"])
    assert r.exit_code == 0, r.output
    side = pq.read_table(out).to_pydict()
    ep, w = np.asarray(side["episode_index"]), np.asarray(side["weight"])
    flag = np.asarray(side["takeover"])
    np.testing.assert_array_equal(w[ep > 0], np.where(flag[ep > 0], 9.0, 1.0))  # IWR fill
    assert np.all(np.isnan(np.asarray(side["v_mc"])[ep > 0]))
    summary = json.loads(F.summary_path(out).read_text())
    assert summary["filled_episodes"] == [1, 2]
    # The takeover episode (1) was filled: no critic-scored autonomous frame is left to summarise,
    # and its IWR-filled frames do not pass for unmasked critic weights.
    assert summary["n_autonomous_frames"] == 0 and summary["autonomous_weight"]["median"] is None


def test_cli_passes_every_option_to_the_params(v30, tmp_path):
    from typer.testing import CliRunner

    from vfjax.cli import app

    root, run, _ = v30
    p = W.WeightParams(scheme="soft", takeover_weight=5.0, v_bin_threshold=0.4, soft_floor=0.2,
                       horizon=7, awr_beta=0.5, w_min=0.2, w_max=4.0, all_episodes=True)  # fmt: skip
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in dataclasses.asdict(p).items()]
    flags = [f for f in flags if not f.startswith("--all-episodes")] + ["--all-episodes"]
    out = tmp_path / "w.parquet"
    r = CliRunner().invoke(app, ["weights", str(run), "--dataset", str(root), "--out", str(out),
                                 *flags])  # fmt: skip
    assert r.exit_code == 0, r.output
    applied = p.at_fps(read_frame_table(root)["fps"])  # horizon_s: what the 7 frames last
    assert json.loads(F.summary_path(out).read_text())["params"] == dataclasses.asdict(applied)


def test_predictions_of_another_dataset_are_refused(v30, tmp_path):
    root, _, tiny = v30
    frames = read_frame_table(root)
    longer = write_predictions(tmp_path / "p.parquet", (20, 35, 40), tiny.takeover)
    with pytest.raises(W.WeightsError, match=r"episode 1 frame 30 .*does not match"):
        S.join(frames, F.read_predictions(longer), 0, "p.parquet")
    flipped = write_predictions(tmp_path / "q.parquet", LENGTHS, lambda e, k: e == 2)
    with pytest.raises(W.WeightsError, match="episode 1 frame 15: the takeover flag differs"):
        S.join(frames, F.read_predictions(flipped), 0, "q.parquet")


def test_v2_dataset_without_takeover_flag(tmp_path):
    pytest.importorskip("av")
    import tiny_lerobot as tiny

    root = tiny.write_v2(tmp_path / "v21", lengths=(12, 9), size=(16, 16))
    preds = write_predictions(tmp_path / "p.parquet", (12, 9), lambda e, k: False)
    frames = read_frame_table(root)
    assert frames["takeover_key"] is None and frames["fps"] == 10.0
    joined = S.join(frames, F.read_predictions(preds), 0, "p.parquet")
    side = S.build_sidecar(joined, W.WeightParams(scheme="awr"))
    assert side.table.num_rows == 21
    assert np.all(np.asarray(side.table["weight"]) == 1.0)
    assert side.summary["n_takeover_episodes"] == 0
