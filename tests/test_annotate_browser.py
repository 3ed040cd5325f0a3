"""`vf annotate`: the annotation page in a real Chromium.

The browser tests start `vf annotate` as its own process on a LeRobot v3.0 dataset that
lerobot's own writer made (three episodes in one video file per camera, a takeover flag) and
drive the page with the keyboard the way a person does; the tables on disk are then read with
the project's validator. The server's rules over plain HTTP: tests/test_annotate_api.py.

A page's refused saves (422, 409) are logged by Chromium as "Failed to load resource" console
errors; the tests count exactly those they provoke and allow no other console error.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import tiny_lerobot as tiny
from annotate_helpers import FPS, LENGTHS, TASK, tables, write_run
from toy import free_port
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.formats.annotations import Interval, read_annotations
from vfjax.formats.lerobot import read_lerobot_episodes

runner = CliRunner()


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
