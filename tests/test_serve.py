"""The live critic: a real websocket server on loopback, a real tiny LeRobot dataset, real DINOv3.

One module fixture runs the job's chain on a tiny dataset (vf extract with a random-initialised
ViT-S/16 at 32 px, vf train of the tiny model for one epoch, vf export) and starts the server on
a free port of 127.0.0.1 in a background thread.
"""

import itertools
import json
import time
import urllib.request

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402
from conftest import vf_serve_process  # noqa: E402
from toy import VIEWS_TOML, offline_values  # noqa: E402

from vfjax.cli import app  # noqa: E402
from vfjax.client import CriticClient, CriticError, health  # noqa: E402
from vfjax.formats.wire import pack, unpack  # noqa: E402

runner = CliRunner()
CAMERA = "observation.images.cam_high"
LIMIT = 1 << 20  # the test server's message limit: 1 MiB


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    from features.serve import Critic, CriticServer, ServeOptions, build_encoder
    from vfjax.formats.export import load_export_config

    tmp = tmp_path_factory.mktemp("serve")
    (tmp / "views.toml").write_text(VIEWS_TOML)
    dataset = tiny.write_v2(tmp / "ds", lengths=(30, 45, 70))
    run(
        "extract", dataset, "--out", tmp / "store", "--views", tmp / "views.toml",
        "--random-init", "--encoder-size", "vit-s16", "--resolution", "32", "--batch-size", "8",
        "--features-dtype", "float32", "--stride-s", "0.5",
    )  # fmt: skip
    run(
        "train", tmp / "store", "--out", tmp / "run", "--config", "tiny",
        "--set", "train.max_epochs=2", "--set", "data.task=insertion",
    )  # fmt: skip
    run("export", tmp / "run", "--out", tmp / "export")
    config = load_export_config(tmp / "export")
    critic = Critic(tmp / "export", build_encoder(config), ServeOptions(max_message_bytes=LIMIT))
    server = CriticServer(critic, "127.0.0.1", 0)
    port = server.start_in_thread()
    yield {"tmp": tmp, "dataset": dataset, "uri": f"ws://127.0.0.1:{port}", "server": server}
    server.stop()


def test_replayed_episode_matches_offline_evaluation_of_the_same_frames(chain):
    import pyarrow.parquet as pq
    from PIL import Image

    tmp, out = chain["tmp"], chain["tmp"] / "replay"
    assert health(chain["uri"])
    t0 = time.perf_counter()
    res = run(
        "replay", chain["dataset"], "--episode", "2", "--server", chain["uri"], "--out", out,
        "--speed", "2",
    )  # fmt: skip
    elapsed = time.perf_counter() - t0
    assert "replayed episode 2" in res.output and "RANDOM-INITIALISED" in res.output
    answers = pq.read_table(out / "answers.parquet").to_pydict()
    v_mc, p_fail, ts = offline_values(tmp, 2)
    assert len(answers["v_mc"]) == len(v_mc) == 14  # 7 s at a 0.5 s stride; the window is 8
    assert elapsed >= (ts[-1] - ts[0]) / 2  # streamed at the recorded rate (here twice as fast)
    np.testing.assert_allclose(answers["timestamp"], ts, atol=1e-6)
    np.testing.assert_allclose(answers["v_mc"], v_mc, atol=2e-5)
    np.testing.assert_allclose(answers["p_fail"], p_fail, atol=2e-5)
    assert answers["frame_index"][:3] == [0, 5, 10] and set(answers["episode_index"]) == {2}
    # The export has no evaluation: the default threshold 0.5, alerting on a single tick.
    assert answers["alert"] == [p >= 0.5 for p in answers["p_fail"]]
    assert Image.open(out / "monitor.png").size[0] > 600
    # The same replay again needs --force.
    res = runner.invoke(app, ["replay", str(chain["dataset"]), "--episode", "2", "--server",
                              chain["uri"], "--out", str(out), "--speed", "0"])  # fmt: skip
    assert res.exit_code == 2 and "--force" in res.output


def _tick(k, h=48, w=64):
    return {CAMERA: tiny.frame(0, k, h, w)}, tiny.state(0, k), 0.5 * k


def _raw(data, dtype, shape):
    """A request whose image is a hand-made (and here broken) msgpack-numpy array."""
    array = {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}
    return pack({"images": {CAMERA: array}, "state": tiny.state(0, 0), "timestamp": 0.0})


def test_bad_input_gets_an_error_and_every_session_goes_on(chain):
    a, b = CriticClient(chain["uri"]), CriticClient(chain["uri"])
    meta = a.metadata
    assert meta["cameras"] == [CAMERA] and meta["state_dim"] == 4 and meta["seq_len"] == 8
    assert meta["session"] != b.metadata["session"] and "time_note" in meta
    good = {"images": _tick(0)[0], "state": _tick(0)[1], "timestamp": 0.0}
    img, st = _tick(0)[0][CAMERA], _tick(0)[1]
    bad_cases = [
        (b"\xc1 not msgpack", "malformed message"),
        (pack([1, 2, 3]), "a request must be a map"),
        (pack({**good, "images": {}}), f"missing camera(s) {CAMERA}"),
        (pack({**good, "images": {CAMERA: img[..., :2]}}), "expected uint8 [H, W, 3]"),
        (pack({**good, "images": {CAMERA: img.astype(np.float32)}}), "float32 [48, 64, 3]"),
        (pack({**good, "images": {CAMERA: img[:8]}}), "sides must be 16 to 4096 px"),
        (pack({**good, "state": st[:3]}), "state has shape [3], expected [4]"),
        (pack({**good, "state": "high"}), "state must be a numeric array of length 4"),
        (pack({**good, "timestamp": float("nan")}), "timestamp must be finite"),
        (_raw(b"\0" * 10, "|u1", [48, 64, 3]), "needs 9216 bytes"),
        (_raw(b"\0" * 8, "|O", [1]), "not allowed on the wire"),
        (b"\x00" * (LIMIT + 1), f"over the server's limit of {LIMIT} bytes"),
    ]
    answers_a = []
    for k, (data, message) in enumerate(bad_cases):
        reply = a.send_bytes(data)
        assert reply["type"] == "error" and message in reply["error"], (message, reply)
        images, state, t = _tick(k)  # the other session is served in between
        assert b.infer(images, state, t)["type"] == "value"
        if k % 4 == 0:  # and the session that sent the bad request goes on too
            j = len(answers_a)
            answers_a.append(a.infer(*_tick(j)))
    # Problems that depend on the session's episode so far.
    j = len(answers_a)
    with pytest.raises(CriticError, match=r"timestamp 0 s is not after the previous tick's 1 s"):
        a.infer(*_tick(0)[:2], 0.0)
    with pytest.raises(
        CriticError, match=r"image is 32x32, this episode's earlier ticks were 48x64"
    ):
        a.infer({CAMERA: tiny.frame(0, j, 32, 32)}, *_tick(j)[1:])
    a._ws.send("a text frame")
    assert "send binary msgpack" in unpack(a._ws.recv())["error"]
    assert "reset must be true or false" in a.send_bytes(pack({"reset": "no"}))["error"]
    answers_a.append(a.infer(*_tick(j)))
    # The errors left A's window as it was: a fresh session sent only the good ticks agrees.
    with CriticClient(chain["uri"]) as c:  # openpi's call shape: one observation dict
        assert c.get_server_metadata() is c.metadata
        clean = [
            c.infer(dict(zip(("images", "state", "timestamp"), _tick(k), strict=True)))
            for k in range(len(answers_a))
        ]
    for x, y in zip(answers_a, clean, strict=True):
        assert x["v_mc"] == pytest.approx(y["v_mc"], abs=1e-6)
        assert x["p_fail"] == pytest.approx(y["p_fail"], abs=1e-6)
        assert x["window"] == y["window"]
    assert set(answers_a[-1]["timing_ms"]) == {"unpack", "upload", "encode", "head", "total"}
    # A client that checks its ticks refuses a bad one before sending it, by the server's rules
    # (vfjax.formats.wire.check_tick): neither bad tick below reaches the server's session.
    with CriticClient(chain["uri"], check=True) as c:
        assert c.infer(*_tick(0))["tick"] == 0
        with pytest.raises(CriticError, match=r"not sent: timestamp 0 s is not after .* 0 s"):
            c.infer(*_tick(0))
        with pytest.raises(CriticError, match=r"not sent: .*sides must be 16 to 4096 px"):
            c.infer({CAMERA: img[:8]}, *_tick(1)[1:])
        assert c.infer(*_tick(1))["tick"] == 1
    # reset starts a new episode; a disconnect frees the session.
    a.reset()
    assert a.infer(*_tick(0))["window"] == 1
    server = chain["server"]
    n = len(server.sessions)
    a.close()
    deadline = time.monotonic() + 10
    while len(server.sessions) >= n and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(server.sessions) == n - 1
    with urllib.request.urlopen(chain["uri"].replace("ws", "http") + "/healthz") as r:
        assert r.status == 200 and json.loads(r.read())["sessions"] == n - 1
    assert b.infer(*_tick(20))["type"] == "value"
    b.close()


def test_serve_refuses_a_missing_export_and_an_encoder_it_cannot_rebuild(chain, tmp_path):
    import shutil

    res = runner.invoke(app, ["serve", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and "not an export (no config.json)" in res.output
    other = tmp_path / "export"
    shutil.copytree(chain["tmp"] / "export", other)
    config = json.loads((other / "config.json").read_text())
    config["encoder"] |= {"random_init": False, "weights": "/w/dinov3", "weights_sha256": "ab" * 32}
    (other / "config.json").write_text(json.dumps(config))
    res = runner.invoke(app, ["serve", str(other)])
    assert res.exit_code == 2 and "pass --encoder-weights with those weights" in res.output
    res = runner.invoke(app, ["serve", str(chain["tmp"] / "export"), "--encoder-size", "vit-b16"])
    assert (
        res.exit_code == 2
        and "--encoder-size vit-b16, but the feature store was encoded with" in (res.output)
    )


@pytest.mark.slow
def test_vf_serve_as_a_process_answers_a_client(chain, vf_exe):
    """The console script's flags reach the critic, it answers, and its log says where it and
    its monitor page are (tests/test_monitor.py's browser test runs its server in a thread of the
    test process: the process, its flags and the monitor address it prints are checked here)."""
    export = chain["tmp"] / "export"
    args = ("--p-fail-threshold", "0.25", "--sustain", "2")
    with vf_serve_process(vf_exe, export, *args) as (uri, log):
        with CriticClient(uri) as c:
            assert c.metadata["threshold"] == 0.25
            assert c.metadata["threshold_source"] == "--p-fail-threshold"
            assert c.metadata["sustain"] == 2
            answers = [c.infer(*_tick(k)) for k in range(3)]
    above = [a["p_fail"] >= 0.25 for a in answers]
    assert [a["window"] for a in answers] == [1, 2, 3]
    # --sustain 2: an alert once two ticks in a row are at or above the threshold.
    assert [a["alert"] for a in answers] == [False] + [
        x and y for x, y in itertools.pairwise(above)
    ]
    http = uri.replace("ws://", "http://")
    assert f"serving {export} on {uri}" in log[0]
    assert f"monitor page: {http}/monitor\n" in log[0]


def test_serve_listens_on_loopback_unless_told_and_then_wants_a_key(tmp_path, monkeypatch):
    monkeypatch.delenv("VF_API_KEY", raising=False)
    res = runner.invoke(app, ["serve", str(tmp_path), "--host", "0.0.0.0"])
    assert res.exit_code == 2 and "--host 0.0.0.0 would accept connections from other" in res.output
    res = runner.invoke(app, ["serve", str(tmp_path), "--host", "0.0.0.0", "--allow-remote"])
    assert res.exit_code == 2 and "--allow-remote needs an API key" in res.output
    res = runner.invoke(app, ["serve", str(tmp_path), "--max-rate-hz", "-1"])
    assert res.exit_code == 2 and "--max-rate-hz must be >= 0" in res.output
    # With a key (flag or environment) the bind is allowed: the export is what fails next.
    monkeypatch.setenv("VF_API_KEY", "k")
    res = runner.invoke(app, ["serve", str(tmp_path), "--host", "0.0.0.0", "--allow-remote"])
    assert res.exit_code == 2 and "not an export (no config.json)" in res.output


def test_a_server_with_a_key_refuses_clients_without_it_and_limits_rates(chain, monkeypatch):
    from features.serve import Critic, CriticServer, ServeOptions, build_encoder
    from vfjax.formats.export import load_export_config

    monkeypatch.delenv("VF_API_KEY", raising=False)
    config = load_export_config(chain["tmp"] / "export")
    critic = Critic(chain["tmp"] / "export", build_encoder(config), ServeOptions(max_rate_hz=1))
    server = CriticServer(critic, "127.0.0.1", 0, api_key="s3cret")
    uri = f"ws://127.0.0.1:{server.start_in_thread()}"
    try:
        assert health(uri)  # the health check needs no key
        with pytest.raises(CriticError, match="the server wants an API key"):
            CriticClient(uri)
        with pytest.raises(CriticError, match="the server wants an API key"):
            CriticClient(uri, api_key="wrong")
        monkeypatch.setenv("VF_API_KEY", "s3cret")  # the client finds the key in the environment
        with CriticClient(uri) as c:
            # One token a second: the first tick is served, the next, sent as soon as it is
            # answered (well within the second), is refused without being encoded.
            assert c.infer(*_tick(0))["type"] == "value"
            with pytest.raises(CriticError, match="over the server's rate limit of 1 requests"):
                c.infer(*_tick(1))
            time.sleep(1.05)  # a token again: served, the session intact
            assert c.infer(*_tick(2))["type"] == "value"
    finally:
        server.stop()


def test_a_tick_held_in_the_encoder_stalls_neither_the_health_check_nor_a_new_session(
    chain, monkeypatch
):
    """Encoding runs off the event loop: while one session's tick is held inside the critic
    (a gate it waits at), /healthz answers and a new session gets its metadata; once the gate
    opens, the held tick is answered."""
    import threading

    critic = chain["server"].critic
    gate, entered, real = threading.Event(), threading.Event(), critic.handle

    def held(session, data):
        entered.set()
        gate.wait(30)
        return real(session, data)

    monkeypatch.setattr(critic, "handle", held)
    with CriticClient(chain["uri"]) as a:
        images, state, t = _tick(0)
        a._ws.send(pack({"images": images, "state": state, "timestamp": t}))
        assert entered.wait(30)  # the tick is inside the critic, held
        assert health(chain["uri"])
        with CriticClient(chain["uri"]) as b:
            assert b.get_server_metadata()["cameras"] == [CAMERA]
        assert not gate.is_set()  # all of the above happened while the tick was held
        gate.set()
        assert unpack(a._ws.recv(timeout=30))["type"] == "value"
