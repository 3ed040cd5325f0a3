"""`vf annotate`: the annotation page in a real Chromium, the server's rules over plain HTTP.

The browser tests start `vf annotate` as its own process on a LeRobot v3.0 dataset that
lerobot's own writer made (three episodes in one video file per camera, a takeover flag) and
drive the page with the keyboard the way a person does; the tables on disk are then read with
the project's validator. The fast tests talk to the aiohttp application in-process (its test
server: real sockets, real HTTP) about what must never happen: a file outside the datasets
served, an invalid or stale edit written, a request without the token answered.

A page's refused saves (422, 409) are logged by Chromium as "Failed to load resource" console
errors; the tests count exactly those they provoke and allow no other console error.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import tiny_lerobot as tiny
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.formats.annotations import Interval, read_annotations
from vfjax.formats.lerobot import read_lerobot_episodes
from vfjax.formats.stages import get_task

TASK = get_task("transfer-cube")
LENGTHS = (20, 30, 25)  # at 10 fps: 2 s, 3 s, 2.5 s; one v3.0 file holds all three
FPS = 10
runner = CliRunner()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@contextlib.contextmanager
def annotate_process(vf_exe: str, *args: str, port: int | None = None, timeout_s: float = 60):
    """`vf annotate ARGS` as its own process on a loopback port until it answers; yields
    `(url, proc)`. Stopped with SIGINT at the end unless the test killed it."""
    port = port or free_port()
    cmd = [vf_exe, "annotate", *map(str, args), "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}/"
    try:
        deadline = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                if get(url + "api/datasets")[0] == 200:
                    break
            except OSError:
                time.sleep(0.2)
        assert proc.poll() is None, proc.stdout.read()
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.communicate()


@pytest.fixture(scope="module")
def v30_dataset(tmp_path_factory) -> Path:
    """Three episodes by lerobot's writer (v3.0), two cameras, H.264, takeover from frame 12 of
    episode 1; copied per test so that each test annotates its own."""
    return tiny.write_v30(tmp_path_factory.mktemp("v30") / "rollouts", lengths=LENGTHS, fps=FPS)


def copy_dataset(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def tables(root: Path) -> dict[str, bytes | None]:
    d = root / "annotations"
    return {
        n: (d / n).read_bytes() if (d / n).exists() else None
        for n in ("failures.csv", "intervals.csv", "severity.csv")
    }


# ------------------------------------------------------------------------ page helpers

VIDEOS_READY = """() => { const v = [...document.querySelectorAll('#videos video')];
  return v.length > 0 && v.every(x => x.readyState >= 2 && !x.seeking); }"""
# The master video's decoded frame: the episode (blue = 40 e) and the frame (tiny_lerobot draws
# a white 8x8 square at (3k mod (h-8), 5k mod (w-8)) on a picture with no green elsewhere).
DECODED = """() => { const v = document.querySelector('#videos video');
  const c = document.createElement('canvas'); c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext('2d'); g.drawImage(v, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data; let y0 = 1e9, x0 = 1e9, blue = 0, n = 0;
  for (let y = 0; y < c.height; y++) for (let x = 0; x < c.width; x++) {
    const i = 4 * (y * c.width + x);
    if (d[i + 1] > 128) { y0 = Math.min(y0, y); x0 = Math.min(x0, x); } else { blue += d[i + 2]; n++; } }
  return {currentTime: v.currentTime, from: Number(v.dataset.from), y: y0, x: x0, blue: blue / n}; }"""


def saved(page, action, state="saved"):
    """Do `action` (a key, or a function), then wait until the page's saves are answered and the
    last one ended in `state` (saved, refused, conflict, offline)."""
    n = page.evaluate("S.saveCount")
    action() if callable(action) else page.keyboard.press(action)
    settled = "!S.saving && !S.dirty && " if state != "offline" else ""
    page.wait_for_function(
        f"S.saveCount > {n} && {settled}"
        f"document.querySelector('#save-status').dataset.state === '{state}'",
        timeout=60_000,
    )


def press(page, key: str, times: int = 1):
    for _ in range(times):
        page.keyboard.press(key)


def at_frame(page, k: int, episode: int | None = None) -> dict:
    """Seek state after the keys: the readout's frame, and the frame the video decoded (with
    `episode`, polled until it is episode's frame k: the seeked frame is painted after
    `seeked`)."""
    page.wait_for_function(
        f"document.querySelector('#frame-readout').dataset.frame == '{k}'", timeout=60_000
    )
    page.wait_for_function(VIDEOS_READY, timeout=60_000)
    if episode is not None:
        y, x = (3 * k) % (48 - 8), (5 * k) % (64 - 8)
        page.wait_for_function(
            f"() => {{ const d = ({DECODED})(); return d.y === {y} && d.x === {x} && "
            f"Math.abs(d.blue - {40 * episode}) < 12; }}",
            timeout=60_000,
        )
    return page.evaluate(DECODED)


def assert_shows_frame(decoded: dict, episode: int, k: int, h=48, w=64):
    assert (decoded["y"], decoded["x"]) == ((3 * k) % (h - 8), (5 * k) % (w - 8)), decoded
    assert abs(decoded["blue"] - 40 * episode) < 12, decoded


def open_episode(page, n_presses: int, episode: int):
    press(page, "n", n_presses)
    page.wait_for_function(
        f"document.querySelector('#ep-title').textContent.trim() === '{episode}'"
    )
    page.wait_for_function(VIDEOS_READY)


def refusals(console) -> list[str]:
    return [e for e in errors(console) if "status of 422" in e or "status of 409" in e]


def errors(console) -> list[str]:
    """The console's errors, less the video requests the media player itself cancels (it
    aborts a range request when a seek needs other bytes: `net::ERR_ABORTED`, no error)."""
    return [
        e
        for e in console.errors
        if not (e.startswith("requestfailed: ") and "/video/" in e and "ERR_ABORTED" in e)
    ]


def unexpected(errors: list[str], allowed=()) -> list[str]:
    return [e for e in errors if not any(a in e for a in allowed)]


# --------------------------------------------------------------------------- the browser


@pytest.mark.slow
@pytest.mark.torch
def test_annotate_a_failure_and_an_interval_with_the_keyboard(vf_exe, v30_dataset, tmp_path):
    from browser import chromium_page, screenshot

    root = copy_dataset(v30_dataset, tmp_path)
    episodes = read_lerobot_episodes(root)
    reason = "dropped the cube during the handover"
    port = free_port()
    with (
        annotate_process(vf_exe, root, "--task", TASK.name, port=port) as (url, proc),
        chromium_page() as (page, console),
    ):
        page.set_default_timeout(60_000)  # generous: CI machines are slower
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']")
        assert page.locator("#episodes li").count() == 3
        open_episode(page, 1, 1)  # n: episode 1, the second episode of its v3.0 video file
        # seeking: 15 frames on, then one second on and back, frame-accurate in the concatenated
        # file (the frame decoded is episode 1's frame 15, at from_timestamp + t)
        press(page, "ArrowRight", 15)
        press(page, "Shift+ArrowRight")
        press(page, "Shift+ArrowLeft")
        decoded = at_frame(page, 15, 1)
        assert decoded["from"] == pytest.approx(2.0)
        assert decoded["currentTime"] - decoded["from"] == pytest.approx(1.5, abs=0.5 / FPS)
        assert_shows_frame(decoded, 1, 15)
        # playing at twice the speed: every camera follows the first within half a frame, and
        # the frame shown when it stops is the one named
        press(page, "+")
        press(page, " ")
        page.wait_for_function(
            "Number(document.querySelector('#frame-readout').dataset.frame) > 15", timeout=60_000
        )
        press(page, " ")
        k = int(page.locator("#frame-readout").get_attribute("data-frame"))
        assert 15 < k <= LENGTHS[1] - 1
        assert_shows_frame(at_frame(page, k, 1), 1, k)
        offsets = page.evaluate(
            "[...document.querySelectorAll('#videos video')].map(v => v.currentTime - v.dataset.from)"
        )
        assert len(offsets) == 2 and max(offsets) - min(offsets) <= 0.5 / FPS
        assert page.evaluate("document.querySelector('#videos video').playbackRate") == 2
        press(page, "-")
        press(page, "ArrowLeft", k - 15)
        at_frame(page, 15)
        # the takeover segment of the dataset is on the page's timeline data
        assert page.evaluate("S.cur.takeovers") == [[1.2, 3.0]]

        # x: a failure, but without a reason the validator cannot give stages_done: refused,
        # its message shown, nothing written
        saved(page, "x", "refused")
        assert (
            "stages_done is blank and there is no reason" in page.locator("#problems").inner_text()
        )
        assert tables(root) == dict.fromkeys(tables(root))  # no table exists yet
        saved(page, "f", "refused")  # t_fail at frame 15: still no reason
        press(page, "r")
        page.fill("#reason", reason)  # one input event: no partial reason is saved (or refused)
        page.wait_for_selector(f"#stage[data-stages-done='{TASK.match(reason)}']")
        assert TASK.stages[TASK.match(reason)] in page.locator("#stage").inner_text()
        saved(page, "Enter")  # saved as typed, and on leaving the box
        ann = read_annotations(root / "annotations", episodes, TASK).episodes[1]
        assert (ann.outcome, ann.t_fail, ann.stages_done, ann.reason) == (
            "failure", 1.5, TASK.match(reason), reason
        )  # fmt: skip

        # a mistake interval: [ at frame 5, ] at frame 12 (ends after it), severity 2 (0.6); the
        # end is 1.3 s floored below float32(1.3) = 1.29999995 (labels compare t < end)
        press(page, "Home")
        press(page, "ArrowRight", 5)
        at_frame(page, 5)
        press(page, "[")
        press(page, "ArrowRight", 7)
        at_frame(page, 12)
        saved(page, "]")
        saved(page, "2")
        page.wait_for_function("document.querySelector('#intervals tbody tr') !== null")
        ann = read_annotations(root / "annotations", episodes, TASK).episodes[1]
        assert ann.intervals == (Interval(0.5, 1.299999, 0.6),)
        res = runner.invoke(app, ["annotations", "check", str(root), "--task", TASK.name])
        assert res.exit_code == 0, res.output
        assert "mistake intervals: 1" in res.output

        # an edit the validator refuses (a success with a t_fail row) is shown and not written
        before = tables(root)
        saved(page, "s", "refused")
        assert "failure row for a successful episode" in page.locator("#problems").inner_text()
        assert tables(root) == before
        saved(page, "x")
        assert tables(root) == before
        assert not unexpected(errors(console), ("status of 422",)), console.errors
        assert len(refusals(console)) == 3  # x, f and s: refused for what they mark, once each
        n_before_kill = len(errors(console))

        # the server dies mid-session: everything marked before is on disk
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        ann = read_annotations(root / "annotations", episodes, TASK).episodes[1]
        assert (ann.t_fail, ann.intervals) == (1.5, (Interval(0.5, 1.299999, 0.6),))
        # a mark made while it is down stays in the tab and is saved once it is back
        saved(page, "3", "offline")
        n_offline = page.evaluate("S.saveCount")
        with annotate_process(vf_exe, root, "--task", TASK.name, port=port):
            page.wait_for_function(
                f"S.saveCount > {n_offline} && !S.dirty && !S.saving && "
                "document.querySelector('#save-status').dataset.state === 'saved'",
                timeout=60_000,
            )  # the page retries every 2 s
            n_errors = len(errors(console))
            assert read_annotations(root / "annotations", episodes, TASK).episodes[1].intervals[
                0
            ].severity == pytest.approx(1.0)
            # a reload (or a new tab) shows what is on disk
            page.reload()
            page.wait_for_selector("body[data-ready='1']")
            assert page.locator("#episodes li[data-episode='1']").get_attribute("data-status") == (
                "annotated"
            )
            open_episode(page, 1, 1)
            assert page.locator("#outcome-failure").is_checked()
            assert float(page.locator("#t-fail").input_value()) == 1.5
            assert page.locator("#reason").input_value() == reason
            cells = page.locator("#intervals tbody tr").first.locator("input")
            assert [float(cells.nth(i).input_value()) for i in range(3)] == [0.5, 1.299999, 1.0]
            screenshot(page, tmp_path, "annotate_after_restart.png")

            # someone else changes the tables: the page's next edit is refused, not written
            with (root / "annotations" / "intervals.csv").open("a") as f:
                f.write("2,success,,,,,,,,,\n")
            edited = tables(root)
            saved(page, "0", "conflict")
            assert "changed on disk" in page.locator("#problems").inner_text()
            assert tables(root) == edited
            page.click("#reload")
            page.wait_for_selector("#use-draft", timeout=60_000)  # the episode reloaded
            page.wait_for_function(VIDEOS_READY, timeout=60_000)
            li = page.locator("#episodes li[data-episode='2']")
            assert li.get_attribute("data-status") == "annotated"  # the other edit is shown
            # the refused marks are kept beside what is on disk, and nothing is saved over it:
            # a key changes nothing until the person chooses
            assert "changed on disk since the marks" in page.locator("#problems").inner_text()
            assert page.locator("#use-draft").is_visible()
            press(page, "s")
            assert page.locator("#save-status").get_attribute("data-state") == "conflict"
            assert tables(root) == edited
            page.click("#discard-draft")
            assert page.evaluate("S.stale") is None
            assert tables(root) == edited
            late = errors(console)[n_errors:]
            assert not unexpected(late, ("status of 409",)), late
            assert len(refusals(console)) == 4
        # the errors while the server was down are the page's failed saves, nothing else
        down = errors(console)[n_before_kill:n_errors]
        assert all("ERR_CONNECTION_REFUSED" in e or "requestfailed" in e for e in down), down


@pytest.mark.slow
@pytest.mark.torch
def test_the_critic_orders_the_episodes_and_offers_its_onset(vf_exe, v30_dataset, tmp_path):
    from browser import chromium_page, screenshot

    root = copy_dataset(v30_dataset, tmp_path)
    run = write_run(tmp_path / "run", root)
    with (
        annotate_process(vf_exe, root, "--task", TASK.name, "--run", run) as (url, _),
        chromium_page() as (page, console),
    ):
        page.set_default_timeout(60_000)  # generous: CI machines are slower
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']")
        # ordered by disagreement: episode 2 (unannotated, p_fail up to 0.9) before episode 1
        # (0.4), episode 0 without predictions last; the first one is opened
        order = page.locator("#episodes li").evaluate_all("els => els.map(e => e.dataset.episode)")
        assert order == ["2", "1", "0"]
        page.wait_for_function("document.querySelector('#ep-title').textContent.trim() === '2'")
        assert "1.2 s" in page.locator("#suggestion").inner_text()
        press(page, "r")
        page.fill("#reason", "left gripper missed the cube")
        saved(page, "Enter")  # a note while the outcome is unknown
        saved(page, "a")  # accept the critic's onset as t_fail (a failure)
        ann = read_annotations(root / "annotations", read_lerobot_episodes(root), TASK)
        assert (ann.episodes[2].t_fail, ann.episodes[2].stages_done) == (1.2, 2)
        decoded = at_frame(page, 12)
        assert_shows_frame(decoded, 2, 12)
        # a success with a recovered mistake where the critic's p_fail rises (episode 1)
        page.click("#episodes li[data-episode='1']")
        page.wait_for_function("document.querySelector('#ep-title').textContent.trim() === '1'")
        page.wait_for_function(VIDEOS_READY)
        saved(page, "s")
        press(page, "ArrowRight", 8)
        at_frame(page, 8)
        press(page, "[")
        press(page, "ArrowRight", 8)
        at_frame(page, 16)
        saved(page, "]")
        saved(page, "3")
        ann = read_annotations(root / "annotations", read_lerobot_episodes(root), TASK)
        assert ann.episodes[1].outcome == "success"
        assert ann.episodes[1].intervals == (Interval(0.8, 1.7, 1.0),)  # frames 8 to 16
        press(page, "ArrowRight", 4)
        at_frame(page, 20)
        screenshot(page, tmp_path, "annotate.png")
        assert not errors(console), console.errors

        # the server cannot write (its answer here: 500 with the error): the page says so and
        # does not retry; the tab then dies. The marks are kept in the browser, and a new tab
        # restores them and saves them.
        page.route(
            "**/api/episode/**",
            lambda r: (
                r.fulfill(status=500, json={"error": "cannot write (disk full)"})
                if r.request.method == "POST"
                else r.continue_()
            ),
        )
        press(page, "r")
        page.fill("#reason", "regrasped after a slip")  # kept on input
        page.keyboard.press("Escape")  # leaves the box: saved at once, refused with the 500
        page.wait_for_function(
            "document.querySelector('#save-status').dataset.state === 'error' && !S.saving"
        )
        assert "disk full" in page.locator("#problems").inner_text()
        kept = page.evaluate("JSON.stringify(Object.fromEntries(Object.entries(localStorage)))")
        browser = page.context.browser
        page.close()  # no beforeunload, no further save
        other = browser.new_page()  # the same browser profile: its localStorage as left
        other.add_init_script(
            f"const kept = {kept}; for (const k in kept) localStorage.setItem(k, kept[k]);"
        )
        other.set_default_timeout(60_000)
        other.goto(url)
        other.wait_for_selector("body[data-ready='1']")
        assert "kept in this browser for episode(s) 1" in other.locator("#banner").inner_text()
        if other.evaluate("S.cur.episode") != 1:  # the list's first episode is opened at start
            other.click("#episodes li[data-episode='1']")
        other.wait_for_function(
            "document.querySelector('#save-status').dataset.state === 'saved' && !S.dirty"
        )
        assert "restored from this browser are saved" in other.locator("#problems").inner_text()
        ann = read_annotations(root / "annotations", read_lerobot_episodes(root), TASK)
        assert ann.episodes[1].reason == "regrasped after a slip"
        assert other.evaluate("localStorage.length") == 0  # saved: the draft is gone


@pytest.mark.slow
def test_a_v21_av1_dataset_plays(vf_exe, shared_dir, tmp_path):
    from browser import chromium_page

    root = tmp_path / "g1"
    shutil.copytree(shared_dir / "datasets" / "g1_pick_bottle_v21", root)
    (root / "annotations").mkdir()
    (root / "annotations" / "task.toml").write_text(
        'name = "pick-bottle"\nstages = ["reach", "grasp", "lift"]\n'
    )
    with annotate_process(vf_exe, root) as (url, _), chromium_page() as (page, console):
        page.set_default_timeout(60_000)  # generous: CI machines are slower
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']")
        assert page.locator("#episodes li").count() == 12
        page.wait_for_function(VIDEOS_READY)
        press(page, "l")  # five seconds on: frame 150 at 30 fps
        page.wait_for_function("document.querySelector('#frame-readout').dataset.frame == '150'")
        page.wait_for_function(VIDEOS_READY)
        t = page.evaluate("document.querySelector('#videos video').currentTime")
        assert t == pytest.approx(5.0, abs=0.5 / 30)
        assert not errors(console), console.errors


# ------------------------------------------------------------------------------ the run


def write_run(run: Path, root: Path) -> Path:
    """A run directory as `vf train` + `vf eval` leave it, as far as `vf annotate` reads it:
    assets.json naming the store's datasets, eval/predictions.parquet (the project's writer)
    and eval/metrics.json's alert rule. Episode 1 rises to p_fail 0.4, episode 2 to 0.9 from
    1.0 s (sustained from the sample at 1.2 s), episode 0 has no predictions."""
    from vfjax.formats.predictions import PREDICTION_COLUMNS, write_predictions

    rows = []
    for e, peak, rise in ((1, 0.4, 1.0), (2, 0.9, 1.0)):
        for t in np.arange(0, LENGTHS[e] / FPS, 0.2):
            p = peak if t >= rise else 0.1
            rows.append((e, t, 1 - p, p))
    n = len(rows)
    cols = {c: np.zeros(n) for c in PREDICTION_COLUMNS}
    cols["dataset"] = np.zeros(n, np.int64)
    cols["episode_index"] = np.array([r[0] for r in rows], np.int64)
    cols["episode"] = cols["episode_index"]
    cols["timestamp"] = np.array([r[1] for r in rows])
    cols["v_mc"] = np.array([r[2] for r in rows])
    cols["p_fail"] = np.array([r[3] for r in rows])
    cols["source"] = np.array(["rollout"] * n)
    cols["split"] = np.array(["val"] * n)
    cols["takeover"] = np.zeros(n, bool)
    write_predictions(cols, run / "eval" / "predictions.parquet")
    (run / "eval" / "metrics.json").write_text(
        json.dumps({"alert": {"threshold": 0.5, "sustain_samples": 2}})
    )
    sources = [{"root": str(root), "n_episodes": len(LENGTHS)}]
    (run / "assets.json").write_text(
        json.dumps({"store": {"url": "x", "meta": {"sources": sources}}})
    )
    return run


# ------------------------------------------------------------------------ fast: the rules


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
    assert "--token" in res.stderr and "Traceback" not in res.output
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


def test_an_edit_keeps_every_other_line_of_the_tables(tmp_path):
    from vfjax.annotate import tables as T

    intervals = (
        "\ufeffepisode,outcome,duration_s,start_1,end_1,start_2,end_2,start_3,end_3,stages_done,reason\r\n"
        "0,unknown,2.0,,,,,,,,\r\n"
        "\r\n"
        '1,success,2.5,0.5,0.75,,,,,,"regrasped, then fine"\r\n'
        "2,unknown,3.0,,,,,,,,\r\n"
    )
    failures = "episode,t_fail\n"  # hand-written, without stages_done and reason
    parsed = {
        "failures.csv": T.Table.parse("failures.csv", failures.encode()),
        "intervals.csv": T.Table.parse("intervals.csv", intervals.encode()),
        "severity.csv": T.Table.parse("severity.csv", None),
    }
    state = {"outcome": "failure", "t_fail": 0.3 + 0.1, "reason": "dropped it", "intervals": [
        {"start": 0.1, "end": 0.2, "severity": 1.0}]}  # fmt: skip
    out = T.edited_tables(parsed, 2, state, 3.0)
    lines = out["intervals.csv"].decode().split("\r\n")
    assert lines[:4] == intervals.split("\r\n")[:4]  # BOM, header, other rows, blank line kept
    assert lines[4] == "2,failure,3.0,0.1,0.2,,,,,,dropped it"
    assert out["failures.csv"].decode() == (
        "episode,t_fail,reason\n2,0.4,dropped it\n"
    )  # the header grew by the column the row needs; 0.30000000000000004 is 0.4
    assert out["severity.csv"].decode() == "episode,interval,severity\n2,1,1.0\n"
    # and back to unknown: the template row returns, the other tables lose the rows
    again = {n: T.Table.parse(n, out.get(n, parsed[n].data)) for n in T.NAMES}
    back = T.edited_tables(again, 2, {"outcome": "unknown", "intervals": []}, 3.0)
    assert back["intervals.csv"].decode().split("\r\n")[4] == "2,unknown,3.0,,,,,,,,"
    assert back["failures.csv"].decode() == "episode,t_fail,reason\n"
    assert csv.reader(back["severity.csv"].decode().splitlines()).__next__() == [
        "episode", "interval", "severity"
    ]  # fmt: skip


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


def test_the_onset_is_the_first_sustained_alert():
    from vfjax.annotate.server import Critic, suggested_onset

    t = np.arange(8) * 0.5
    p = np.array([0.1, 0.7, 0.2, 0.6, 0.8, 0.9, 0.1, 0.1])
    curve = {"timestamp": t, "p_fail": p}
    assert suggested_onset(Critic(0.5, 1, {}), curve) == 0.5
    assert suggested_onset(Critic(0.5, 2, {}), curve) == 2.0  # the blip at 0.5 s is not one
    assert suggested_onset(Critic(0.95, 1, {}), curve) is None


def test_a_missing_aiohttp_names_the_annotate_extra():
    from vfjax.cli import EXTRAS
    from vfjax.cli.errors import message

    assert EXTRAS["annotate"] == ("annotate",)
    text = message(ModuleNotFoundError("No module named 'aiohttp'", name="aiohttp"), ("annotate",))
    assert text == (
        "aiohttp is not installed (this command needs the annotate extra): "
        "pip install 'vfjax[annotate]'"
    )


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


def test_the_default_sustain_is_vf_evals():
    import ast

    from vfjax.annotate.server import DEFAULT_SUSTAIN

    tree = ast.parse((Path(__file__).parents[1] / "vfjax/eval_run.py").read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "evaluate_run")
    names = [a.arg for a in fn.args.kwonlyargs]
    default = fn.args.kw_defaults[names.index("sustain")]
    assert ast.literal_eval(default) == DEFAULT_SUSTAIN


@pytest.mark.parametrize("fps", [10, 30])
def test_a_marked_time_is_never_after_its_frame(fps):
    """Labels compare a frame's time t with t_fail (t < t_fail: before the failure) and with an
    interval (start <= t < end): a time written for frame k must not be above k / fps, in
    float64 or as the dataset's float32 timestamp, and must be above frame k - 1's."""
    from vfjax.annotate import tables as T

    k = np.arange(fps * 120)  # two minutes of frames
    t64 = k / fps
    t32 = (k / fps).astype(np.float32)
    text = [T._cell(t, "t_fail", time=True, fps=fps) for t in t64]
    written = np.array([float(x) for x in text])
    # what is read back and written again is written the same (the page resends it)
    assert [T._cell(w, "t_fail", time=True, fps=fps) for w in written] == text
    assert np.all(written <= t64) and np.all(written <= t32.astype(np.float64))
    assert np.all(written.astype(np.float32) <= t32)  # compared in float32 too
    assert np.all(written[1:] > t64[:-1]) and np.all(written[1:] > t32[:-1])
    assert np.all(t64 - written < 1e-5)
    # through an edit: the row written names the frame itself
    parsed = {n: T.Table.parse(n, None) for n in T.NAMES}
    state = {"outcome": "failure", "t_fail": 2 / fps, "reason": "x",
             "intervals": [{"start": 7 / fps, "end": 9 / fps}]}  # fmt: skip
    out = T.edited_tables(parsed, 0, state, 5.0, fps)
    t_fail = float(out["failures.csv"].decode().splitlines()[1].split(",")[1])
    assert t_fail <= np.float32(2 / fps) and t_fail > 1 / fps


def _three_tables(root: Path):
    from vfjax.annotate import tables as T

    d = root / "annotations"
    parsed = {n: T.Table.parse(n, None) for n in T.NAMES}
    state = {"outcome": "failure", "t_fail": 1.0, "reason": "missed the cube",
             "intervals": [{"start": 0.2, "end": 0.4, "severity": 0.6}]}  # fmt: skip
    return d, T.edited_tables(parsed, 0, state, 2.0)


def test_a_kill_between_renames_is_finished_as_a_set(tmp_path):
    from vfjax.annotate import tables as T

    d, files = _three_tables(tmp_path)
    assert sorted(files) == sorted(T.NAMES)
    real = T._rename
    calls = []

    class Killed(BaseException):
        pass

    def dies_after_one(src, dst):
        if calls:
            raise Killed
        calls.append(dst)
        real(src, dst)

    T._rename = dies_after_one
    try:
        with pytest.raises(Killed):
            T.write_tables(d, files)
    finally:
        T._rename = real
    on_disk = {n: (d / n).read_bytes() if (d / n).exists() else None for n in T.NAMES}
    assert sum(on_disk[n] == files[n] for n in T.NAMES) == 1  # half applied, journal there
    assert (d / T.JOURNAL_FILE).is_file() and T.needs_recovery(d)
    with T.locked(d):
        assert T.recover(d)
    assert {n: (d / n).read_bytes() for n in T.NAMES} == files
    assert sorted(p.name for p in d.iterdir()) == sorted([T.LOCK_FILE, *T.NAMES])


def test_a_kill_before_the_journal_leaves_the_old_tables(tmp_path):
    from vfjax.annotate import tables as T

    d, files = _three_tables(tmp_path)
    real = T._write_temp
    n = []

    def dies_on_the_third(directory, name, data):
        if len(n) == 2:
            raise OSError(28, "No space left on device", str(directory / name))
        n.append(name)
        return real(directory, name, data)

    T._write_temp = dies_on_the_third
    try:
        with pytest.raises(OSError):
            T.write_tables(d, files)
    finally:
        T._write_temp = real
    assert sorted(p.name for p in d.iterdir()) == []  # no table, no temporary left
    # two writers' temporaries never share a name
    a, b = T._write_temp(d, "failures.csv", b"a"), T._write_temp(d, "failures.csv", b"b")
    assert a != b and a.parent == b.parent == d
    with T.locked(d):
        T.recover(d)
    assert not a.exists() and not b.exists()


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
