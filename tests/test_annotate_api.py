"""`vf annotate`: the server's rules over plain HTTP.

The tests talk to the aiohttp application in-process (its test server: real sockets, real
HTTP) about what must never happen: a file outside the datasets served, an invalid or stale
edit written, a request without the token answered; and about what it serves: a run's critic
overlay, two datasets side by side. The page in a real Chromium: tests/test_annotate_browser.py.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
import tiny_lerobot as tiny
from annotate_helpers import TASK, tables, write_run
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.formats.annotations import Interval, read_annotations
from vfjax.formats.lerobot import read_lerobot_episodes

runner = CliRunner()


@pytest.fixture
def v21_dataset(tmp_path) -> Path:
    return tiny.write_v2(tmp_path / "ds", lengths=(20, 25), codec="h264")


def with_client(app_, fn):
    """Run `fn(client)` against the app on a real loopback socket (aiohttp's test server)."""
    from aiohttp.test_utils import TestClient, TestServer

    async def main():
        async with TestClient(TestServer(app_)) as client:
            return await fn(client)

    return asyncio.run(main())


def make(root: Path, **kw):
    from vfjax.annotate import server

    ds = server.open_annotated(0, root, TASK, None)
    return server.make_app([ds], **kw), ds


async def raw_get(client, path: str) -> tuple[int, bytes]:
    """GET `path` exactly as written (no client normalises its `..`): a raw HTTP/1.1 request."""
    reader, writer = await asyncio.open_connection("127.0.0.1", client.server.port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


@pytest.mark.torch  # PyAV writes the tiny dataset's video
def test_nothing_outside_the_datasets_is_served(v21_dataset, tmp_path):
    (tmp_path / "secret.txt").write_text("secret")
    # a symbolic link inside the dataset that leads out of it: refused like any other path
    linked = v21_dataset / "videos/chunk-000/observation.images.cam_high/episode_000000.mp4"
    linked.unlink()
    linked.symlink_to(tmp_path / "secret.txt")
    app_, _ = make(v21_dataset)
    video = v21_dataset / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4"

    async def probe(client):
        out = {}
        for path in (
            "/video/0/0/0",  # the link
            "/video/0/1/0",
            "/video/0/1/../../../secret.txt",
            "/video/0/1/%2e%2e%2f%2e%2e%2fsecret.txt",
            "/video/0/..%2F..%2F/0",
            "/video/1/0/0",
            "/video/0/7/0",
            "/video/0/1/1",
            "/static/..%2Fserver.py",
            "/static/../server.py",
            "/static/app.js/../../tables.py",
            "/../../secret.txt",
            "/%2e%2e/%2e%2e/secret.txt",
            "/api/episode/0/-1",
            "/api/episode/0/1%2F..%2F..",
        ):
            out[path] = await raw_get(client, path)
        r = await client.get("/video/0/1/0", headers={"Range": "bytes=10-19"})
        out["range"] = (r.status, await r.read())
        return out

    out = with_client(app_, probe)
    status, body = out.pop("/video/0/1/0")
    assert (status, body) == (200, video.read_bytes())
    assert out.pop("range") == (206, video.read_bytes()[10:20])
    for path, (status, body) in out.items():
        assert status in (400, 404), (path, status)
        assert b"secret" not in body and b"import" not in body, path

    # a video path in the metadata that leads out of the dataset is not served either
    info = json.loads((v21_dataset / "meta/info.json").read_text())
    info["video_path"] = "../secret.txt"
    (v21_dataset / "meta/info.json").write_text(json.dumps(info))
    app_, _ = make(v21_dataset)

    async def outside(client):
        r = await client.get("/video/0/0/0")
        return r.status, await r.read()

    status, body = with_client(app_, outside)
    assert status == 404 and b"secret" not in body


@pytest.mark.torch
def test_a_token_is_needed_on_every_request_and_a_remote_bind_needs_one(v21_dataset):
    res = runner.invoke(app, ["annotate", str(v21_dataset), "--host", "0.0.0.0"])
    assert res.exit_code == 2, res.output
    assert "error: --host 0.0.0.0 would let other machines" in res.stderr
    assert "--api-key" in res.stderr and "Traceback" not in res.output
    # The former name of the option still works for a release, and says so; both at once must
    # be the same secret.
    res = runner.invoke(app, ["annotate", str(v21_dataset), "--token", "short"])
    assert res.exit_code == 2 and "--token is deprecated" in res.stderr, res.output
    assert "--api-key must be at least 8 characters" in res.stderr
    res = runner.invoke(
        app, ["annotate", str(v21_dataset), "--token", "s3cret-one", "--api-key", "s3cret-two"]
    )
    assert res.exit_code == 2 and "give --api-key alone" in res.stderr, res.output
    app_, _ = make(v21_dataset, token="s3cret-token", local=False)

    async def probe(client):
        out = [(await client.get(p)).status for p in ("/", "/api/episodes", "/video/0/0/0")]
        out.append((await client.get("/api/episodes?token=wrong")).status)
        r = await client.get("/?token=s3cret-token")  # the first visit sets the cookie
        out.append(r.status)
        out.append((await client.get("/api/episodes")).status)
        out.append((await client.get("/video/0/0/0")).status)
        return out

    assert with_client(app_, probe) == [401, 401, 401, 401, 200, 200, 200]


@pytest.mark.torch
def test_a_token_with_url_characters_works_and_its_cookie_is_the_ports(v21_dataset):
    from urllib.parse import parse_qs, urlsplit

    from vfjax.annotate import server

    token = "a+b&c#d=e%f g"
    url = server.page_url("http://127.0.0.1:8790/", token)
    assert parse_qs(urlsplit(url).query) == {"token": [token]} and "#" not in url
    app_, _ = make(v21_dataset, token=token, local=False)

    async def probe(client):
        r = await client.get("/" + url.removeprefix("http://127.0.0.1:8790/"))
        cookie = r.headers.get("Set-Cookie", "")
        after = (await client.get("/api/episodes")).status
        wrong = (await client.get("/api/episodes?token=a b&c")).status  # a '+' read as space
        return r.status, cookie, client.server.port, after, wrong

    status, cookie, port, after, wrong = with_client(app_, probe)
    assert status == 200 and after == 200 and wrong == 401
    assert cookie.startswith(f"vf_annotate_token_{port}=")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie


@pytest.mark.torch
def test_a_local_server_refuses_foreign_hosts_and_cross_site_posts(v21_dataset):
    app_, _ = make(v21_dataset)

    async def probe(client):
        r1 = await client.get("/api/episodes", headers={"Host": "evil.example:80"})
        r2 = await client.post(
            "/api/episode/0/0", data="version=x", headers={"Content-Type": "text/plain"}
        )
        r3 = await client.post(
            "/api/episode/0/0",
            json={"version": "x", "state": {}},
            headers={"Origin": "http://evil.example"},
        )
        return r1.status, r2.status, r3.status

    assert with_client(app_, probe) == (403, 415, 403)
    assert not (v21_dataset / "annotations").exists()


def post(ds, episode: int, body: dict):
    """POST an edit of `episode` as the page does, with the version it last loaded unless the
    body names one."""
    from vfjax.annotate import server

    async def go(client):
        current = await (await client.get(f"/api/episode/0/{episode}")).json()
        body.setdefault("version", current["version"])
        r = await client.post(f"/api/episode/0/{episode}", json=body)
        return r.status, await r.json()

    return with_client(server.make_app([ds]), go)


@pytest.mark.torch
def test_a_stale_or_invalid_edit_is_not_written(v21_dataset):
    _, ds = make(v21_dataset)
    ok = {"outcome": "failure", "t_fail": 1.0, "reason": "missed the cube", "intervals": []}
    status, reply = post(ds, 0, {"state": ok})
    assert status == 200, reply
    before = tables(v21_dataset)
    # an invalid edit: the validator's message, nothing written
    bad = {
        **ok,
        "intervals": [{"start": 0.5, "end": 1.0, "severity": 0.3}, {"start": 0.8, "end": 1.5}],
    }
    status, reply = post(ds, 0, {"state": bad})
    assert status == 422
    assert any("overlapping intervals: interval 2" in p["text"] for p in reply["problems"])
    assert tables(v21_dataset) == before
    # the tables changed on disk since the page loaded them: 409, not overwritten
    path = v21_dataset / "annotations" / "intervals.csv"
    path.write_text(path.read_text() + "1,success,,,,,,,,,\n")
    edited = tables(v21_dataset)
    status, reply = post(ds, 0, {"state": {**ok, "t_fail": 1.5}, "version": "0" * 16})
    assert status == 409 and "changed on disk" in reply["error"]
    assert tables(v21_dataset) == edited
    # with the current version the same edit goes through and keeps the other row
    status, reply = post(ds, 0, {"state": {**ok, "t_fail": 1.5}})
    assert status == 200, reply
    result = read_annotations(v21_dataset / "annotations", ds.episodes, TASK)
    assert result.episodes[0].t_fail == 1.5 and result.episodes[1].outcome == "success"


@pytest.mark.torch
def test_the_run_overlay_and_the_disagreement_order(v21_dataset, tmp_path):
    from vfjax.annotate import server

    ds = server.open_annotated(0, v21_dataset, TASK, None)
    run = write_run(tmp_path / "run", v21_dataset)
    assert server.attach_run(run, [ds]) == []
    app_ = server.make_app([ds])

    async def probe(client):
        ep1 = await (await client.get("/api/episode/0/1")).json()
        ep0 = await (await client.get("/api/episode/0/0")).json()
        rows = (await (await client.get("/api/episodes")).json())["episodes"]
        return ep1, ep0, rows

    ep1, ep0, rows = with_client(app_, probe)
    assert ep1["critic"]["onset"] is None and ep1["critic"]["threshold"] == 0.5
    assert ep1["critic"]["sustain"] == 2 and ep1["critic"]["warning"] is None
    assert "no predictions for this episode" in ep0["critic"]["note"]
    assert [r["disagreement"] for r in rows] == [None, pytest.approx(0.4)]
    # a run of other datasets says so; a run without `vf eval` is refused with the command
    other = server.open_annotated(0, v21_dataset, TASK, None)
    write_run(tmp_path / "other", tmp_path / "elsewhere")
    (note,) = server.attach_run(tmp_path / "other", [other])
    assert "none of them" in note and str(tmp_path / "elsewhere") in note
    # RUN/eval is the run too
    again = server.open_annotated(0, v21_dataset, TASK, None)
    assert server.attach_run(run / "eval", [again]) == [] and again.critic is not None
    # no threshold recorded: no onsets, said; no metrics.json: said, vf eval's sustain
    metrics = run / "eval" / "metrics.json"
    metrics.write_text(json.dumps({"alert": {"threshold": None, "sustain_samples": 1}}))
    ds2 = server.open_annotated(0, v21_dataset, TASK, None)
    (warning,) = server.attach_run(run, [ds2])
    assert "no alert threshold" in warning and ds2.critic.threshold is None
    assert server.suggested_onset(ds2.critic, ds2.critic.curves[2]) is None
    metrics.unlink()
    ds3 = server.open_annotated(0, v21_dataset, TASK, None)
    (warning,) = server.attach_run(run, [ds3])
    assert "no metrics.json" in warning and "no suggested onsets" in warning
    assert (ds3.critic.threshold, ds3.critic.sustain) == (None, server.DEFAULT_SUSTAIN)
    # a run that records no dataset paths: its one dataset is the one given, said so
    (run / "assets.json").write_text(json.dumps({"store": {}}))
    ds4 = server.open_annotated(0, v21_dataset, TASK, None)
    notes = server.attach_run(run, [ds4])
    assert any("records no store" in n and "taken to be" in n for n in notes), notes
    assert ds4.critic is not None and set(ds4.critic.curves) == {1, 2}
    (tmp_path / "bare").mkdir()
    res = runner.invoke(app, ["annotate", str(v21_dataset), "--task", TASK.name, "--run",
                              str(tmp_path / "bare")])  # fmt: skip
    assert res.exit_code == 2 and "run `vf eval" in res.stderr, res.output


@pytest.mark.torch
def test_two_datasets_are_served_side_by_side(tmp_path):
    from vfjax.annotate import server

    a = tiny.write_v2(tmp_path / "a", lengths=(20, 25), codec="h264")
    b = tiny.write_v2(tmp_path / "b", lengths=(15,), codec="h264")
    opened = [server.open_annotated(i, r, TASK, None) for i, r in enumerate((a, b))]
    ok = {"outcome": "success", "intervals": [{"start": 0.2, "end": 0.4, "severity": 0.3}]}

    async def probe(client):
        rows = (await (await client.get("/api/episodes")).json())["episodes"]
        video = await (await client.get("/video/1/0/0")).read()
        version = (await (await client.get("/api/episode/1/0")).json())["version"]
        r = await client.post("/api/episode/1/0", json={"version": version, "state": ok})
        return rows, video, r.status

    rows, video, status = with_client(server.make_app(opened), probe)
    assert [(r["d"], r["episode"]) for r in rows] == [(0, 0), (0, 1), (1, 0)]
    b_video = b / "videos/chunk-000/observation.images.cam_high/episode_000000.mp4"
    assert video == b_video.read_bytes()
    assert status == 200
    assert not (a / "annotations").exists()  # each dataset's edits go to its own tables
    ann = read_annotations(b / "annotations", read_lerobot_episodes(b), TASK).episodes[0]
    assert ann.intervals == (Interval(0.2, 0.4, 0.3),)


@pytest.mark.torch
def test_a_bad_hand_made_row_is_shown_invalid_and_blocks_only_its_episode(v21_dataset):
    from vfjax.annotate import server

    d = v21_dataset / "annotations"
    d.mkdir()
    (d / "intervals.csv").write_text("episode,outcome,reason\n1,fail,\n")
    _, ds = make(v21_dataset)

    async def rows(client):
        return (await (await client.get("/api/episodes")).json())["episodes"]

    listed = with_client(server.make_app([ds]), rows)
    assert [r["status"] for r in listed] == ["not annotated", "invalid"]
    status, reply = post(ds, 0, {"state": {"outcome": "success", "reason": "fine"}})
    assert status == 200, reply
    assert (d / "intervals.csv").read_text() == (
        "episode,outcome,reason\n0,success,fine\n1,fail,\n"
    )  # the bad row is kept as written, for its author to correct
    status, reply = post(ds, 1, {"state": {"outcome": "fail", "reason": ""}})
    assert status == 422 and "outcome 'fail' is not one of" in reply["problems"][0]["text"]


@pytest.mark.torch
def test_a_save_holds_the_lock_and_a_write_error_is_said(v21_dataset, monkeypatch):
    import fcntl

    from vfjax.annotate import server
    from vfjax.annotate import tables as T

    _, ds = make(v21_dataset)
    real = T.write_tables
    held = []

    def checking(directory, files):
        with open(directory / T.LOCK_FILE, "rb") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                held.append(True)
        real(directory, files)

    monkeypatch.setattr(T, "write_tables", checking)
    ok = {"outcome": "failure", "t_fail": 1.0, "reason": "missed the cube", "intervals": []}
    status, reply = post(ds, 0, {"state": ok})
    assert status == 200 and held == [True], reply

    def failing(directory, files):
        raise PermissionError(13, "Permission denied", str(directory / "failures.csv"))

    monkeypatch.setattr(T, "write_tables", failing)
    before = tables(v21_dataset)
    status, reply = post(ds, 0, {"state": {**ok, "t_fail": 1.5}})
    assert status == 500, reply
    assert "Permission denied" in reply["error"] and "failures.csv" in reply["error"]
    assert tables(v21_dataset) == before
    assert server.save_episode(ds, 0, {"version": 1})[0] == 400


@pytest.mark.torch
def test_a_dataset_given_twice_is_named(v21_dataset):
    res = runner.invoke(app, ["annotate", str(v21_dataset), str(v21_dataset), "--task", TASK.name])
    assert res.exit_code == 2 and "given twice" in res.stderr, res.output
    assert str(v21_dataset.resolve()) in res.stderr or str(v21_dataset) in res.stderr
