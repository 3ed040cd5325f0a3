"""Episodes as rerun recordings: `vf replay --rrd` and `vf eval --rrd`, read back with rerun's
own dataframe API (`rr.dataframe.load_recording`).

Each recording is checked on both timelines lerobot's viewer uses (`frame_index`, `timestamp`):
V_mc and p_fail equal to the answers or predictions written, the threshold constant, the alert,
mistake and takeover flags and log lines at the right frames, and a camera frame (the one the
critic saw, as JPEG) at each frame time. A tiny LeRobot dataset gives real videos; the replay's
server is a stand-in client, and the evaluation's predictions are hand-made, so no model runs.
"""

import dataclasses
import io
from typing import ClassVar

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

pytest.importorskip("av")
rr = pytest.importorskip("rerun")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402

from features import rerun_rec as R  # noqa: E402
from vfjax.cli import app  # noqa: E402

runner = CliRunner()
CAMERA = "observation.images.cam_high"
FPS, STRIDE, STEP = 10, 0.5, 5  # the tiny dataset's rate; the critic's stride in seconds, frames


def column(rec, entity, component, index=R.FRAME_TIMELINE):
    """{time on `index` -> the value logged there} of one component of one entity."""
    table = rec.view(index=index, contents={entity: [component]}).select().read_all()
    times = table.column(index)
    if pa.types.is_timestamp(times.type):
        times = times.cast(pa.int64())  # ns since the epoch: lerobot logs seconds as timestamps
    values = table.column(f"/{entity}:{component}").to_pylist()
    return {t: v for t, v in zip(times.to_pylist(), values, strict=True) if v is not None}


def scalars(rec, entity, index=R.FRAME_TIMELINE):
    return {t: v[0] for t, v in column(rec, entity, "Scalars:scalars", index).items()}


def image(blob) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(bytes(blob[0]))).convert("RGB"))


def assert_track(rec, frame_index, timestamp, **series):
    """Each series of `series` (entity -> values per tick) at each tick's frame and time."""
    ns = [round(t * 1e9) for t in timestamp]
    for entity, values in series.items():
        want = np.asarray(values, np.float64)
        got = scalars(rec, entity)
        assert list(got) == list(frame_index), entity
        np.testing.assert_allclose(list(got.values()), want, err_msg=entity)
        by_time = scalars(rec, entity, R.TIME_TIMELINE)
        assert all(abs(a - b) < 1000 for a, b in zip(by_time, ns, strict=True)), entity
        np.testing.assert_allclose(list(by_time.values()), want, err_msg=entity)


def log_lines(rec) -> dict[int, list[str]]:
    return column(rec, R.LOG, "TextLog:text")


def test_a_track_reads_back_at_its_frames_and_times(tmp_path):
    n = 12
    frame_index = np.arange(n) * STEP
    timestamp = frame_index / FPS
    rng = np.random.default_rng(0)
    v_mc, p_fail = rng.uniform(size=n), rng.uniform(0, 0.5, size=n)
    p_fail[[3, 7, 8, 9]] = 0.9
    alert = np.zeros(n, bool)
    alert[[8, 9]] = True  # two ticks in a row at or above 0.6
    mistake, takeover = np.zeros(n, bool), np.zeros(n, bool)
    mistake[5:9], takeover[9:] = True, True
    track = R.EpisodeTrack(frame_index, timestamp, v_mc, p_fail, 0.6, alert, mistake, takeover)
    images = np.stack([tiny.frame(0, int(k), 48, 64) for k in frame_index])
    ticks = np.arange(0, n, 3)
    path = R.write_recording(
        tmp_path / "ep.rrd", track, name="tiny/episode_0", info="**hello**",
        frames={CAMERA: images[ticks]}, frame_ticks=ticks,
    )  # fmt: skip
    assert not list(tmp_path.glob("*.tmp*"))  # written whole, by rename
    rec = rr.dataframe.load_recording(path)
    assert rec.application_id() == "tiny/episode_0"
    assert_track(
        rec, frame_index, timestamp,
        **{R.V_MC: v_mc, R.P_FAIL: p_fail, R.THRESHOLD: np.full(n, 0.6), R.ALERT: alert,
           R.MISTAKE: mistake, R.TAKEOVER: takeover},
    )  # fmt: skip
    assert log_lines(rec) == {
        int(frame_index[8]): [f"alert: p_fail {p_fail[8]:.3f} >= 0.6"],
        int(frame_index[5]): ["mistake begins (annotated)"],
        int(frame_index[9]): ["operator takeover begins"],
    }
    blobs = column(rec, CAMERA, "EncodedImage:blob")
    assert list(blobs) == list(frame_index[ticks])
    for k, blob in zip(ticks, blobs.values(), strict=True):
        assert np.abs(image(blob).astype(int) - images[k]).mean() < 6  # JPEG at quality 80
    assert column(rec, CAMERA, "EncodedImage:media_type")[0] == ["image/jpeg"]
    with pytest.raises(R.RecordingError, match="is a directory"):
        R.write_recording(tmp_path, track, name="x")


class StandIn:
    """The critic server's client, answering from the tick number alone; keeps what it saw."""

    seen: ClassVar[list] = []

    def __init__(self, uri):
        self.metadata = {
            "cameras": [CAMERA], "stride_s": STRIDE, "threshold": 0.5, "encoder": "stand-in",
            "threshold_source": "default", "alert_rule": "p_fail >= threshold for 1 tick(s)",
        }  # fmt: skip
        StandIn.seen = []

    def infer(self, images, state, t, reset, episode_duration_s=None):
        k = len(StandIn.seen)
        StandIn.seen.append(images[CAMERA])
        p = 0.9 if k in (2, 3, 5) else 0.1
        timing = {"total": 1.0, "encode": 0.5, "head": 0.5}
        return {"v_mc": k / 10, "v_bin": 1 - p, "p_fail": p, "alert": p >= 0.5,
                "threshold": 0.5, "timing_ms": timing}  # fmt: skip

    def close(self):
        pass


def test_vf_replay_writes_the_episode_it_streamed(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    import features.replay

    monkeypatch.setattr(features.replay, "CriticClient", StandIn)
    dataset = tiny.write_v2(tmp_path / "ds", lengths=(20, 36))
    out, rrd = tmp_path / "replay", tmp_path / "replay" / "episode_1.rrd"
    args = ["replay", str(dataset), "--episode", "1", "--out", str(out), "--speed", "0"]
    res = runner.invoke(app, [*args, "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    assert f"rerun {rrd}" in res.output
    answers = pq.read_table(out / "answers.parquet").to_pydict()
    assert answers["frame_index"] == list(range(0, 36, STEP))
    rec = rr.dataframe.load_recording(rrd)
    assert_track(
        rec, answers["frame_index"], answers["timestamp"],
        **{R.V_MC: answers["v_mc"], R.P_FAIL: answers["p_fail"],
           R.THRESHOLD: answers["threshold"], R.ALERT: answers["alert"]},
    )  # fmt: skip
    assert {k: len(v) for k, v in log_lines(rec).items()} == {10: 1, 25: 1}  # ticks 2 and 5
    blobs = column(rec, CAMERA, "EncodedImage:blob")
    assert list(blobs) == answers["frame_index"]  # a frame at every tick: the one it was sent
    for sent, blob in zip(StandIn.seen, blobs.values(), strict=True):
        assert np.abs(image(blob).astype(int) - sent).mean() < 6
    # Again: --force, as for the other files; a directory is not a recording.
    res = runner.invoke(app, [*args, "--rrd", str(rrd)])
    assert res.exit_code == 2 and "--force" in res.output
    res = runner.invoke(app, [*args[:5], str(tmp_path / "other"), *args[6:], "--rrd", str(out)])
    assert res.exit_code == 2 and "is a directory" in res.output and "Traceback" not in res.output


# ------------------------------------------------------------------------------- vf eval --rrd

LENGTHS = (30, 45)  # frames at 10 fps: 6 and 9 store rows at a 0.5 s stride


def tiny_store(url, dataset):
    """A real feature store of the tiny dataset's rows (features zeros: nothing reads them)."""
    from features.store_writer import ArrayDef, StoreWriter
    from vfjax.formats import store as S

    arrays = {"features": ArrayDef("float32", 4, 64), "state": ArrayDef("float32", 4, 256)}
    for name in ("episode", "index", "frame_index", "timestamp", "intervention"):
        arrays[name] = ArrayDef(S.ROW_ARRAYS[name], None, 256)
    arrays["time_frac"] = ArrayDef("float32", None, 256)
    plan = {
        "format": S.FORMAT, "format_version": S.FORMAT_VERSION, "stride_s": STRIDE,
        "features_dtype": "float32", "n_views": 1, "view_dim": 4,
        "views": [{"name": "high", "camera": CAMERA, "box": None}],
        "state_key": "observation.state", "state_dim": 4,
        "sources": [{"root": str(dataset), "source": "rollout", "fps": FPS}],
        "encoder": {"name": "toy", "resolution": 32, "compute_dtype": "float32",
                    "random_init": True, "seed": 0},
    }  # fmt: skip
    w = StoreWriter(str(url), plan, arrays, sum(-(-n // STEP) for n in LENGTHS), False)
    start = 0
    for e, n in enumerate(LENGTHS):
        fi = np.arange(0, n, STEP)
        t = (fi / FPS).astype(np.float32)
        w.write_episode(e, {
            "features": np.zeros((len(fi), 4), np.float32), "state": np.zeros((len(fi), 4), np.float32),
            "episode": np.full(len(fi), e, np.int32), "index": start + fi,
            "frame_index": fi.astype(np.int32), "timestamp": t, "time_frac": t / t[-1],
            "intervention": np.zeros(len(fi), np.uint8),
        }, {
            "dataset": 0, "episode_index": e, "source": "rollout", "n_frames": n, "fps": FPS,
            "duration_s": n / FPS, "task": tiny.TASK, "outcome": None, "has_intervention": False,
        })  # fmt: skip
        start += n
    w.finalize()
    return S.open_store(str(url))


def predictions(fs):
    """Episode 0 a clean success; episode 1 a mistake from 2.0 s and a takeover from 3.0 s."""
    from vfjax.predict import EpisodeInfo, Predictions

    ep, rows = fs.episodes, fs.load()
    n = fs.n_rows
    t = rows["timestamp"].astype(np.float64)
    second = rows["episode"] == 1
    p_fail = np.where(second & (t >= 2.0), 0.9, 0.1)
    p_fail[np.flatnonzero(second)[-3]] = 0.1  # a dip at 3.0 s: the alert stops, then again
    label_bin = np.where(second & (t >= 2.0), 0.0, 1.0)
    cols = {
        "episode": rows["episode"].astype(np.int64), "dataset": np.zeros(n, np.int64),
        "episode_index": rows["episode"].astype(np.int64), "index": rows["index"],
        "frame_index": rows["frame_index"].astype(np.int64), "timestamp": t,
        "source": np.array(["rollout"] * n), "split": np.array(["val"] * n),
        "takeover": second & (t >= 3.0), "v_mc": np.linspace(0, 1, n), "p_fail": p_fail,
        "v_bin": 1 - p_fail, "label_mc": np.linspace(0, 1, n), "label_bin": label_bin,
        "weight_mc": np.ones(n), "mask_bin": np.ones(n),
    }  # fmt: skip
    episodes = [
        EpisodeInfo(int(e), "rollout", o, "val", int(ep["first_row"][e]), int(ep["n_rows"][e]),
                    float(ep["duration_s"][e]), segments=s)
        for e, o, s in ((0, "success", []), (1, "failure", [(2.0, 4.5)]))
    ]  # fmt: skip
    return Predictions(cols, cols["v_mc"][None], p_fail[None], episodes, fs.provenance(), STRIDE)


def test_vf_eval_writes_one_recording_per_evaluated_episode(tmp_path, monkeypatch):
    import vfjax.eval_run
    from vfjax.evaluate import EvaluatedRun, evaluate
    from vfjax.formats.predictions import PREDICTIONS_FILE
    from vfjax.metrics import sustained_alerts

    dataset = tiny.write_v2(tmp_path / "ds", lengths=LENGTHS)
    fs = tiny_store(tmp_path / "store", dataset)
    pred = predictions(fs)
    source = EvaluatedRun("the run's own validation episodes", "RUN", fs.url, "tiny")
    metrics = dataclasses.replace(evaluate(pred, n_boot=0), source=source)

    def evaluate_run(run, *, out, **kwargs):  # what vf eval writes, without a model
        pred.write(out / PREDICTIONS_FILE)
        return metrics, out / "report.md"

    monkeypatch.setattr(vfjax.eval_run, "evaluate_run", evaluate_run)
    rrd, out = tmp_path / "rrd", tmp_path / "eval"
    res = runner.invoke(app, ["eval", "RUN", "--out", str(out), "--rrd", str(rrd),
                              "--rrd-every", "2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "rerun: 2 recording(s)" in res.output
    threshold, sustain = metrics.detection.threshold, metrics.detection.sustain_samples
    cols = pred.columns
    for e in range(len(LENGTHS)):
        rec = rr.dataframe.load_recording(rrd / f"episode_{e:06d}.rrd")
        rows = cols["episode"] == e
        fi = cols["frame_index"][rows]
        alert = sustained_alerts(cols["p_fail"][rows] >= threshold, sustain)
        assert_track(
            rec, fi, cols["timestamp"][rows],
            **{R.V_MC: cols["v_mc"][rows], R.P_FAIL: cols["p_fail"][rows],
               R.THRESHOLD: np.full(rows.sum(), threshold), R.ALERT: alert,
               R.MISTAKE: cols["label_bin"][rows] == 0, R.TAKEOVER: cols["takeover"][rows]},
        )  # fmt: skip
        blobs = column(rec, CAMERA, "EncodedImage:blob")
        assert list(blobs) == list(fi[::2])  # --rrd-every 2
        for k, blob in blobs.items():
            assert np.abs(image(blob).astype(int) - tiny.frame(e, k, 48, 64)).mean() < 8
    lines = log_lines(rr.dataframe.load_recording(rrd / "episode_000001.rrd"))
    # A mistake from 2.0 s (frame 20), the alert sustained from 2.5 s and after the dip at
    # 3.0 s (the takeover) from 4.0 s.
    assert {k: len(v) for k, v in lines.items()} == {20: 1, 25: 1, 30: 1, 40: 1}
    assert lines[30] == ["operator takeover begins"] and lines[40][0].startswith("alert")

    # The dataset moved away: named once, and the recordings come without camera streams.
    dataset.rename(tmp_path / "moved")
    res = runner.invoke(app, ["eval", "RUN", "--out", str(out), "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    assert res.output.count("no camera streams") == 1 and str(dataset) in res.output
    rec = rr.dataframe.load_recording(rrd / "episode_000000.rrd")
    assert CAMERA not in {c.entity_path.strip("/") for c in rec.schema().component_columns()}
    assert len(scalars(rec, R.V_MC)) == LENGTHS[0] // STEP


@pytest.mark.parametrize(
    "extra, message",
    [(["--rrd-every", "0"], "--rrd-every must be >= 1"), (["--rrd", "FILE"], "is a file")],
)
def test_vf_eval_refuses_a_bad_rrd_flag_before_evaluating(tmp_path, extra, message):
    (tmp_path / "FILE").write_text("")
    extra = [str(tmp_path / a) if a == "FILE" else a for a in extra]
    res = runner.invoke(app, ["eval", str(tmp_path / "no-run"), *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
