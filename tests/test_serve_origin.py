"""Critic sessions and the browser's Origin: no other site's page may use the critic.

A browser sends `Origin` on every websocket it opens, and a websocket is not bound by the
same-origin rule: without a check, any page open in the operator's browser could open a session
on a key-less loopback `vf serve` (cross-site websocket hijacking). The server refuses a session
whose upgrade carries an Origin it was not told to allow (`vf serve --allow-origin`); policy
clients send none. Checked with a real Chromium on a page of another origin, and with the
project's own client, which must not notice.
"""

import http.server
import threading

import numpy as np
import pytest

pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402
from toy import export_encoder, serve_in_thread  # noqa: E402

from experiments import stress_serve as S  # noqa: E402
from vfjax.client import CriticClient  # noqa: E402

# In the page: open a websocket to the critic and say whether it opened.
TRY_SESSION = """url => new Promise(done => {
    const ws = new WebSocket(url);
    ws.onopen = () => { ws.close(); done("open"); };
    ws.onerror = () => done("refused");
})"""


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return S.write_random_export(tmp_path_factory.mktemp("origin") / "export")


@pytest.fixture(scope="module")
def encoder(export):
    return export_encoder(export)


class _Page(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        body = b"<!doctype html><title>another site</title><p>nothing here"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def other_site():
    """A page served from another origin (another port of the same host is another origin)."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Page)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()


def _infer(port) -> dict:
    with CriticClient(f"ws://127.0.0.1:{port}") as client:
        frame = {S.CAMERA: tiny.frame(0, 0, 48, 64)}
        return client.infer(frame, tiny.state(0, 0), 0.0)


def test_a_page_of_another_origin_cannot_open_a_session_unless_allowed(export, encoder, other_site):
    from browser import chromium_page

    closed, closed_port = serve_in_thread(export, encoder)
    allowed, allowed_port = serve_in_thread(
        export, encoder, allow_origins=(other_site.upper() + "/",)
    )
    try:
        with chromium_page() as (page, _console):
            page.goto(other_site + "/")
            assert page.title() == "another site"
            # The default: the page's session is refused, and no session was opened.
            assert page.evaluate(TRY_SESSION, f"ws://127.0.0.1:{closed_port}") == "refused"
            assert len(closed.sessions) == 0
            # The same page on a server told to allow its origin (as typed, in any case).
            assert page.evaluate(TRY_SESSION, f"ws://127.0.0.1:{allowed_port}") == "open"
        # The project's client sends no Origin: served by both, an answer with finite values.
        for port in (closed_port, allowed_port):
            reply = _infer(port)
            assert np.isfinite(reply["v_mc"]) and np.isfinite(reply["p_fail"]), reply
    finally:
        closed.stop()
        allowed.stop()


def test_a_foreign_origin_is_refused_with_a_reason(export, encoder):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    server, port = serve_in_thread(export, encoder, allow_origins=("http://localhost:3000",))
    try:
        with pytest.raises(InvalidStatus, match="403") as refused:
            connect(f"ws://127.0.0.1:{port}", origin="https://evil.example")
        body = refused.value.response.body.decode()
        assert "https://evil.example" in body and "--allow-origin" in body
        with connect(f"ws://127.0.0.1:{port}", origin="http://localhost:3000"):
            pass  # listed: let in
        assert len(server.sessions) <= 1
    finally:
        server.stop()


def test_vf_serve_takes_only_web_origins(tmp_path):
    from typer.testing import CliRunner

    from vfjax.cli import app

    for bad in ("localhost:3000", "http://localhost:3000/app", "ftp://x", "http://"):
        r = CliRunner().invoke(app, ["serve", str(tmp_path), "--allow-origin", bad])
        assert r.exit_code == 2 and "is not a web origin" in r.output, (bad, r.output)
