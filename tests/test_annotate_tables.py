"""`vf annotate`'s tables and rules without a server: an edit of the annotation tables keeps
every other line, a marked time is never after its frame, a write killed anywhere leaves the old
tables or the new set, the critic's suggested onset, and the defaults and messages it shares
with the rest of the project.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest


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
