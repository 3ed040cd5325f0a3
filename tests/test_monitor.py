"""The operator's monitor page of `vf serve` (GET /monitor on the critic's port; docs/serving.md).

The export has random weights (experiments/stress_serve.py's `write_random_export`: the real
tick, meaningless numbers). The tests without a browser run a server in this process: the key,
the host and origin rules, that a monitor is not a session, what its snapshots hold, that a
monitor which never reads is closed without holding up a tick, and the monitor's bookkeeping
(missed ticks, NaN, chunked histories). The browser test runs the server in this process too,
with the module's encoder (`vf serve` as its own process, and its flags and the monitor address
it prints, are tests/test_serve.py's), at a threshold chosen, from a first pass over the same
ticks, to be crossed both ways; it opens /monitor in a real Chromium, steps one session tick by
tick (the page's alert is the server's, on and off again) and watches `vf replay` (the command,
run in a thread of this process) stream an episode of a tiny LeRobot dataset into it.
"""

import itertools
import json
import math
import socket
import threading
import time
import urllib.error
import urllib.request
from urllib.parse import quote

import numpy as np
import pytest

pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402
from toy import export_encoder, serve_in_thread  # noqa: E402

from experiments import stress_serve as S  # noqa: E402
from vfjax.client import CriticClient, CriticError  # noqa: E402

CAMERA = S.CAMERA
SUSTAIN = 3
THRESHOLD = 1e-6  # every p_fail of the random head is above it: each tick counts to the alert
KEY = "s3cr+t/="  # a '+' (parse_qs would read a space) and a '/': percent-encoded in an address
DEADLINE_S = 60  # polls give up after this (a machine 4x slower than a laptop)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return S.write_random_export(tmp_path_factory.mktemp("monitor") / "export")


@pytest.fixture(scope="module")
def encoder(export):
    return export_encoder(export)


def _tick(k, h=48, w=64, e=0):
    return {CAMERA: tiny.frame(e, k, h, w)}, tiny.state(e, k), 0.5 * k


def _get(url, headers=None):
    """(status, body) of a GET, errors included."""
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {})) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def _until(condition, what, timeout_s=DEADLINE_S):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"never {what}"
        time.sleep(0.05)


def test_the_monitor_wants_the_key_and_is_not_a_session(export, encoder):
    """With a key and room for one session: the monitor needs the key (as ?token= or the
    header), answers only for a trusted host and origin, a monitor connection is not a session
    (not counted, not refused by --max-sessions), and it reports the session's ticks."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    server, port = serve_in_thread(
        export, encoder, KEY, threshold=THRESHOLD, sustain=SUSTAIN, max_sessions=1
    )
    http, ws, token = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", quote(KEY, safe="")
    try:
        for url in ("/monitor", f"/monitor?token={token}x", "/monitor/snapshot", "/monitor/ws"):
            status, body = _get(http + url)
            assert status == 401 and "/monitor?token=KEY" in body, (url, status, body)
        for url in ("/monitor/ws", "/monitor/ws?token=wrong"):
            with pytest.raises(InvalidStatus, match="401"):
                connect(ws + url)
        status, page = _get(f"{http}/monitor?token={token}")
        assert status == 200 and '<script src="/monitor/monitor.js"' in page
        assert '<meta name="vf-token"' not in page  # its address has the token already
        status, page = _get(f"{http}/monitor", {"Authorization": f"Api-Key {KEY}"})
        # Let in by the header alone, the page hands its websocket the key.
        assert status == 200 and '<meta name="vf-token" content="s3cr+t/=">' in page
        assert _get(f"{http}/monitor/monitor.js")[0] == 200  # static code, no data: open
        assert _get(f"{http}/monitor/nothing?token={token}")[0] == 404
        # DNS rebinding: another site's name for this address. The host check comes first.
        for url in ("/monitor", "/monitor/snapshot", "/monitor/ws", "/monitor/monitor.js"):
            status, body = _get(f"{http}{url}?token={token}", {"Host": f"evil.example:{port}"})
            assert status == 403 and "evil.example" in body, (url, status, body)
        for host in (f"localhost:{port}", f"[::1]:{port}", "10.1.2.3:22", "127.0.0.1"):
            assert _get(f"{http}/monitor/snapshot?token={token}", {"Host": host})[0] == 200, host
        # A page of another site in the operator's browser may not read the monitor.
        for origin in ("http://elsewhere.example", f"http://evil.example:{port}", "null"):
            with pytest.raises(InvalidStatus, match="403"):
                connect(f"{ws}/monitor/ws?token={token}", origin=origin)
            headers = {"Origin": origin}
            assert _get(f"{http}/monitor/snapshot?token={token}", headers)[0] == 403, origin
        with connect(f"{ws}/monitor/ws?token={token}", origin=f"http://localhost:{port}") as m:
            assert json.loads(m.recv(timeout=DEADLINE_S))["type"] == "snapshot"

        with (
            connect(f"{ws}/monitor/ws?token={token}") as m1,
            connect(f"{ws}/monitor/ws", additional_headers={"Authorization": f"Api-Key {KEY}"}),
        ):
            first = json.loads(m1.recv(timeout=DEADLINE_S))
            assert first["type"] == "snapshot"
            while first["server"]["monitors"] < 2:  # until the second one has opened too
                first = json.loads(m1.recv(timeout=DEADLINE_S))
            assert first["server"]["monitors"] == 2 and first["server"]["sessions"] == 0
            assert json.loads(_get(f"{http}/healthz")[1])["sessions"] == 0
            # Two monitors open, and the one session --max-sessions allows still opens.
            with CriticClient(ws, api_key=KEY) as c:
                sid = c.metadata["session"]
                with pytest.raises(CriticError, match="too many sessions"):
                    CriticClient(ws, api_key=KEY)
                answers = [c.infer(*_tick(k)) for k in range(SUSTAIN)]
                assert [a["alert"] for a in answers] == [False] * (SUSTAIN - 1) + [True]
                assert json.loads(_get(f"{http}/healthz")[1])["sessions"] == 1
                seen = []  # the monitor's incremental points until it has every tick
                while len(seen) < SUSTAIN:
                    snap = json.loads(m1.recv(timeout=DEADLINE_S))
                    (entry,) = [s for s in snap["sessions"] if s["id"] == sid]
                    seen = entry["points"] if entry["full"] else seen + entry["points"]
                fields = snap["fields"]
                rows = [dict(zip(fields, p, strict=True)) for p in seen]
                assert [r["tick"] for r in rows] == [0, 1, 2]
                assert [r["alert"] for r in rows] == [a["alert"] for a in answers]
                assert [r["p_fail"] for r in rows] == [a["p_fail"] for a in answers]
                assert all(r["latency_ms"] > 0 for r in rows) and entry["alert"]
                # Only the export's cameras are kept, and only while a monitor looks.
                assert set(server.sessions[sid].images) == {CAMERA}
                status, body = _get(f"{http}/monitor/snapshot?token={token}")
                (entry,) = json.loads(body)["sessions"]
                assert status == 200 and entry["ticks"] == SUSTAIN and len(entry["points"]) == 3
                assert entry["alert"] and entry["missed"] == 0 and entry["late"] >= 0
                # A reset ends the episode: the alert is off until the next tick says otherwise.
                c.reset()

                def alert_off():
                    body = _get(f"{http}/monitor/snapshot?token={token}")[1]
                    return not json.loads(body)["sessions"][0]["alert"]

                _until(alert_off, "an alert cleared by a reset")

            # Closed, it stays on the monitor, marked closed (a snapshot is up to 250 ms old).
            def snapshot():
                return json.loads(_get(f"{http}/monitor/snapshot?token={token}")[1])

            _until(lambda: snapshot()["server"]["sessions"] == 0, "the session closed")
            assert [s["closed"] is not None for s in snapshot()["sessions"]] == [True]
        _until(lambda: server.monitors == 0, "the monitors gone")
        with CriticClient(ws, api_key=KEY) as c:  # nobody looks: no frames kept
            sid = c.metadata["session"]
            c.infer(*_tick(0))
            assert server.sessions[sid].images is None
    finally:
        server.stop()


def _raw_monitor(port):
    """A monitor that opens the websocket and then never reads (a frozen page), with a small
    receive buffer: what it does not read fills up soon."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(DEADLINE_S)
    sock.connect(("127.0.0.1", port))
    sock.sendall(
        f"GET /monitor/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_a_frozen_or_talking_monitor_is_closed_and_holds_up_no_tick(export, encoder, monkeypatch):
    """A monitor that never reads: the session's ticks go on being answered, and the monitor is
    closed (its slot freed) once a snapshot has waited too long. A monitor that sends anything
    is closed (1003)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    import features.serve as serve

    monkeypatch.setattr(serve, "MONITOR_SNDBUF", 4096)  # fills in a second, not a minute
    monkeypatch.setattr(serve, "MONITOR_SEND_TIMEOUT_S", 1.0)
    server, port = serve_in_thread(export, encoder)
    ws = f"ws://127.0.0.1:{port}"
    rng = np.random.default_rng(0)
    try:
        with connect(f"{ws}/monitor/ws") as talker:
            talker.send("hello")
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    talker.recv(timeout=DEADLINE_S)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1003
        _until(lambda: server.monitors == 0, "the talking monitor gone")

        frozen = _raw_monitor(port)
        try:
            _until(lambda: server.monitors == 1, "the frozen monitor counted")
            with CriticClient(ws) as c:
                answered, deadline = 0, time.monotonic() + 2 * DEADLINE_S
                while server.monitors:  # noise frames: large thumbnails, a full buffer soon
                    assert time.monotonic() < deadline, "the frozen monitor was never closed"
                    noise = rng.integers(0, 256, (240, 320, 3), np.uint8)
                    reply = c.infer({CAMERA: noise}, tiny.state(0, answered), 0.5 * answered)
                    assert reply["tick"] == answered
                    answered += 1
                for k in range(answered, answered + 3):  # and after it
                    assert c.infer(*_tick(k, 240, 320))["tick"] == k
        finally:
            frozen.close()
        # Its slot is free: another monitor opens and is sent snapshots.
        with connect(f"{ws}/monitor/ws") as m:
            assert json.loads(m.recv(timeout=DEADLINE_S))["server"]["monitors"] == 1
    finally:
        server.stop()


def test_the_monitors_bookkeeping():
    """Missed ticks by the session's timestamps, NaN as null, a history sent in chunks."""
    from features.serve import (
        MONITOR_PUSH_POINTS,
        CriticServer,
        Trace,
        _dumps,
        query_token,
        usable_host,
    )

    def reply(k, t, **kw):
        return {"tick": k, "timestamp": t, "v_mc": 0.5, "p_fail": 0.5, "alert": False,
                "above_threshold": False, **kw}  # fmt: skip

    tr, clock = Trace(1, "peer", 0.0), time.perf_counter()
    tr.record(reply(0, 0.0), 0.0, clock, 0.5)
    tr.record(reply(1, 0.5), 0.5, clock, 0.5)
    assert tr.missed == 0
    tr.record(reply(2, 5.5), 5.5, clock, 0.5)  # 10 strides on: 9 ticks were not sent
    assert tr.missed == 9
    tr.error()  # a tick that got an error reply was sent: not missed
    tr.record(reply(3, 6.5), 6.5, clock, 0.5)
    assert tr.missed == 9 and tr.errors == 1
    tr.record(reply(4, 7.2, alert=True), 7.2, clock, 0.5)  # a late-ish tick: not a missed one
    assert tr.missed == 9 and tr.alert
    tr.reset()
    assert not tr.alert
    tr.record(reply(0, 100.0), 8.0, clock, 0.5)  # a new episode: no gap
    assert tr.missed == 9
    tr.record(reply(1, 100.5, v_mc=math.nan, p_fail=math.inf), 8.5, clock, 0.5)
    text = _dumps({"points": list(tr.points)})
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["points"][-1][4:6] == [None, None]

    assert query_token("a=1&token=s3cr+t%2F%3D") == "s3cr+t/="
    assert [usable_host(h) for h in ("0.0.0.0", "::", "::1", "robot")] == [
        "127.0.0.1", "[::1]", "[::1]", "robot"
    ]  # fmt: skip

    # Three sessions of 1200 points: the first state in chunks of MONITOR_PUSH_POINTS.
    critic = type("C", (), {"threshold": 0.5, "threshold_source": "t", "sustain": 1,
                            "stride_s": 0.5, "cameras": (CAMERA,)})()  # fmt: skip
    server = object.__new__(CriticServer)
    server.critic, server.sessions, server.monitors, server.traces = critic, {}, 1, {}
    server._encoder_line = "e"
    now = time.time()
    for sid in (1, 2, 3):
        tr = server.traces[sid] = Trace(sid, "p", now)
        for k in range(1200):
            tr.record(reply(k, 0.05 * k), now - 50 + 0.04 * k, clock, 0.5)
    sent, got = {}, {1: [], 2: [], 3: []}
    for _ in range(5):
        snap = server._snapshot(sent, thumbs=False)
        assert sum(len(e["points"]) for e in snap["sessions"]) <= MONITOR_PUSH_POINTS
        for e in snap["sessions"]:
            got[e["id"]] = e["points"] if e["full"] else got[e["id"]] + e["points"]
    assert all([p[0] for p in got[s]] == list(range(1, 1201)) for s in got)


def _panel(sid):
    return f'[data-session="{sid}"]'


def _wait(page, js, timeout_s=DEADLINE_S):
    """Wait until the page's expression `js` is true. (Polled with page.evaluate: the page's
    Content-Security-Policy forbids the eval that Playwright's wait_for_function uses.)"""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(js):
        assert time.monotonic() < deadline, f"the page never had {js}"
        page.wait_for_timeout(50)


def _wait_attr(page, sid, condition, timeout_s=DEADLINE_S):
    """Wait until the session's panel exists and `condition` (of `d`, its dataset) holds."""
    _wait(
        page,
        f"(() => {{ const p = document.querySelector('{_panel(sid)}');"
        f" if (!p) return false; const d = p.dataset; return {condition}; }})()",
        timeout_s,
    )


def _stepped_ticks():
    """Ticks whose p_fail moves: frames of one episode, then another's, then the first's."""
    return [_tick(k, 240, 320, e=(0 if k < 4 or k >= 8 else 5)) for k in range(12)]


def _alerts(p_fail, threshold, sustain):
    run, out = 0, []
    for p in p_fail:
        run = run + 1 if p >= threshold else 0
        out.append(run >= sustain)
    return out


def _crossing_rule(export, encoder):
    """(threshold, sustain) at which the stepped ticks' alert goes on and then off again, from a
    first pass over them (the random head's p_fail are only known by running it)."""
    from features.serve import Critic, ServeOptions
    from vfjax.formats.wire import pack

    critic = Critic(export, encoder, ServeOptions())
    session = critic.new_session()
    p_fail = []
    for images, state, t in _stepped_ticks():
        message = {"images": images, "state": np.asarray(state, np.float32), "timestamp": t}
        p_fail.append(critic.handle(session, pack(message))["p_fail"])
    levels = sorted(set(p_fail))
    for sustain in (SUSTAIN, 2, 1):
        for lo, hi in itertools.pairwise(levels):
            a = _alerts(p_fail, (lo + hi) / 2, sustain)
            on = a.index(True) if True in a else None
            if on is not None and False in a[on:]:
                return (lo + hi) / 2, sustain
    pytest.fail(f"no threshold turns the alert on and off: p_fail {p_fail}")


@pytest.mark.slow
def test_the_monitor_page_follows_sessions_live_in_chromium(export, encoder, tmp_path):
    import pyarrow.parquet as pq
    from browser import chromium_page, screenshot
    from typer.testing import CliRunner

    from vfjax.cli import app

    threshold, sustain = _crossing_rule(export, encoder)
    dataset = tiny.write_v2(tmp_path / "ds", lengths=(100,))  # 10 s at 10 fps: 20 ticks
    # The server in a thread of this process, with the module's encoder: a `vf serve` process
    # would add its start (imports, the encoder built again), not a path of the page's.
    server, port = serve_in_thread(export, encoder, threshold=threshold, sustain=sustain)
    uri, http = f"ws://127.0.0.1:{port}", f"http://127.0.0.1:{port}"
    try:
        with chromium_page(viewport=(1300, 500)) as (page, console):
            page.goto(http + "/monitor")
            _wait(page, "window.vfMonitor && vfMonitor.connected && vfMonitor.snapshots > 0")
            assert page.locator("#empty").is_visible()
            # One session stepped tick by tick: the page's alert is the server's reply's, tick by
            # tick, as it goes on and off again.
            with CriticClient(uri) as c:
                sid = c.metadata["session"]
                assert (c.metadata["threshold"], c.metadata["sustain"]) == (threshold, sustain)
                _wait_attr(page, sid, "d.ticks === '0'")
                badge = page.locator(f"{_panel(sid)} .badge")
                alerts = []
                for k, tick in enumerate(_stepped_ticks()):
                    answer = c.infer(*tick)
                    alerts.append(answer["alert"])
                    _wait_attr(page, sid, f"d.ticks === '{k + 1}'")
                    panel = page.locator(_panel(sid))
                    assert panel.get_attribute("data-alert") == str(answer["alert"]).lower()
                    assert badge.is_visible() == answer["alert"]
                    assert float(panel.get_attribute("data-last-pfail")) == answer["p_fail"]
                    assert int(panel.get_attribute("data-points")) == k + 1
                on = alerts.index(True)
                assert False in alerts[on:], alerts  # seen on, then off
                assert badge.inner_text() == "VALUE ALERT"
                # The latest frame, downscaled to the thumbnails' 160 px by the server.
                thumb = f"{_panel(sid)} img[data-camera='{CAMERA}']"
                _wait(page, f"document.querySelector({json.dumps(thumb)})?.naturalWidth === 160")

                # `vf replay` streams an episode into the server; its panel follows live. The
                # command runs in a thread (the page is driven from this one): no process start.
                out = tmp_path / "replay"
                cmd = ["replay", str(dataset), "--episode", "0", "--server", uri, "--out", str(out),
                       "--speed", "2"]  # fmt: skip
                result = {}
                replay = threading.Thread(
                    target=lambda: result.update(r=CliRunner().invoke(app, cmd)), daemon=True
                )
                replay.start()
                try:
                    rid = sid + 1
                    _wait_attr(page, rid, "+d.ticks >= 1", timeout_s=2 * DEADLINE_S)
                    # What the page showed, gathered while the episode ran (tick -> its point):
                    # whatever the page's minute has dropped by the end on a slow machine.
                    shown, newest, shot = {}, [], None
                    deadline = time.monotonic() + 2 * DEADLINE_S
                    while len(shown) < 20 or page.evaluate(
                        f"document.querySelector('{_panel(rid)}').dataset.closed !== 'true'"
                    ):
                        assert time.monotonic() < deadline, f"the page's curve stopped at {newest}"
                        series = page.evaluate(f"vfMonitor.series({rid})")
                        cols = (series[f] for f in ("tick", "p_fail", "v_mc", "alert"))
                        for row in zip(*cols, strict=True):
                            shown[row[0]] = row[1:]
                        if series["tick"] and (not newest or series["tick"][-1] != newest[-1]):
                            newest.append(series["tick"][-1])
                            if shot is None and 12 <= len(shown) < 20:  # mid-episode: the figure
                                shot = screenshot(page, tmp_path, "monitor.png")
                        page.wait_for_timeout(50)
                finally:
                    replay.join(2 * DEADLINE_S)
                assert not replay.is_alive(), "vf replay never ended"
                res = result["r"]
                assert res.exit_code == 0, (res.output, res.exception)
            # It grew while the replay ran: its newest tick seen at several values on the way.
            assert newest == sorted(newest) and len([n for n in newest if n < 19]) >= 3, newest
            shot = shot or screenshot(page, tmp_path, "monitor.png")
            answers = pq.read_table(out / "answers.parquet").to_pydict()
            assert len(answers["p_fail"]) == 20
            _wait_attr(page, rid, "d.ticks === '20' && d.closed === 'true'")
            _wait_attr(page, sid, "d.closed === 'true'")
            # The page showed every tick of the replay, with the server's values and alerts.
            assert sorted(shown) == list(range(20))
            rows = [shown[k] for k in range(20)]
            assert [r[0] for r in rows] == pytest.approx(answers["p_fail"], abs=1e-12)
            assert [r[1] for r in rows] == pytest.approx(answers["v_mc"], abs=1e-12)
            assert [r[2] for r in rows] == answers["alert"]
            assert page.locator(f"{_panel(rid)} .badge").is_visible() == answers["alert"][-1]
            assert page.evaluate(f"document.querySelector('{_panel(rid)} img').naturalWidth") == 64
            assert not console.errors, console.errors
    finally:
        server.stop()
