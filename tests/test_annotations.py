"""The annotation tables: validation, outcome resolution, atomic writing, takeover segments.

Reading a dataset's episode durations (`read_lerobot_episodes`) is tested with the LeRobot reader
in test_lerobot_format.py."""

import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vfjax.formats.annotations import (
    AnnotationError,
    EpisodeAnnotation,
    EpisodeInfo,
    Interval,
    Problem,
    read_annotations,
    takeover_segments,
    write_annotations,
)
from vfjax.formats.stages import get_task, load_task

SANDWICH = get_task("sandwich")
EPISODES = {
    0: EpisodeInfo(0, 20.0, source="expert"),
    1: EpisodeInfo(1, 73.5, source="rollout"),
    2: EpisodeInfo(2, 30.0, source="rollout"),
    3: EpisodeInfo(3, 30.0, outcome="success", source="rollout"),
    4: EpisodeInfo(4, 30.0, source="hil"),
    5: EpisodeInfo(5, 30.0, outcome="failure", source="rollout"),
}
FAIL_HEADER = "episode,t_fail,stages_done,reason\n"
IV_HEADER = "episode,outcome,start_1,end_1,start_2,end_2,start_3,end_3,stages_done,reason\n"
SEV_HEADER = "episode,interval,severity\n"


def write_tables(directory: Path, **tables: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in tables.items():
        (directory / f"{name}.csv").write_text(text, encoding="utf-8")
    return directory


def read(directory, episodes=EPISODES, **kwargs):
    return read_annotations(directory, episodes, SANDWICH, **kwargs)


def problems(directory, episodes=EPISODES) -> list[Problem]:
    with pytest.raises(AnnotationError) as e:
        read(directory, episodes)
    return e.value.problems


# One bad row per case: (tables, file with the problem, line, phrase in the message).
# fmt: off
BAD_ROWS = {
    "unknown episode": (
        {"failures": FAIL_HEADER + "1,5.0,1,two patties\n99,1.0,1,x\n"},
        "failures.csv", 3, "not in the dataset",
    ),
    "t_fail outside the episode": (
        {"failures": FAIL_HEADER + "2,,1,two patties\n1,80,2,\n"},
        "failures.csv", 3, "t_fail 80.0 s is outside the episode (0 to 73.5 s)",
    ),
    "negative time": (
        {"intervals": IV_HEADER + "2,success,-1,2,,,,,,\n"},
        "intervals.csv", 2, "start_1 -1.0 s is outside the episode",
    ),
    "end before start": (
        {"intervals": IV_HEADER + "2,success,5,3,,,,,,\n"},
        "intervals.csv", 2, "end 3.0 s is before or at its start 5.0 s",
    ),
    "end equal to start": (
        {"intervals": IV_HEADER + "2,success,5,5,,,,,,\n"},
        "intervals.csv", 2, "before or at its start",
    ),
    "overlapping intervals": (
        {"intervals": IV_HEADER + "2,success,1,5,4,6,,,,\n"},
        "intervals.csv", 2, "overlapping intervals: interval 2 (4.0 to 6.0 s) overlaps interval 1",
    ),
    "intervals out of order": (
        {"intervals": IV_HEADER + "2,success,10,12,1,2,,,,\n"},
        "intervals.csv", 2, "time order",
    ),
    "more than three intervals": (
        {"intervals": "episode,outcome,start_1,end_1,start_2,end_2,start_3,end_3,start_4,end_4\n"
                      "2,success,1,2,3,4,5,6,7,8\n"},
        "intervals.csv", 2, "more than three intervals",
    ),
    "pair with only one end": (
        {"intervals": IV_HEADER + "2,success,1,,,,,,,\n"},
        "intervals.csv", 2, "interval 1 has start_1 but no end_1",
    ),
    "pair after a blank pair": (
        {"intervals": IV_HEADER + "2,success,,,3,4,,,,\n"},
        "intervals.csv", 2, "interval 2 is given but interval 1 is blank",
    ),
    "severity outside [0, 1]": (
        {"intervals": IV_HEADER + "2,success,1,2,,,,,,\n", "severity": SEV_HEADER + "2,1,1.5\n"},
        "severity.csv", 2, "severity 1.5 is outside [0, 1]",
    ),
    "severity not a number": (
        {"intervals": IV_HEADER + "2,success,1,2,,,,,,\n", "severity": SEV_HEADER + "2,1,high\n"},
        "severity.csv", 2, "severity 'high' is not a number",
    ),
    "severity not finite": (
        {"intervals": IV_HEADER + "2,success,1,2,,,,,,\n", "severity": SEV_HEADER + "2,1,nan\n"},
        "severity.csv", 2, "not a finite number",
    ),
    "severity for a missing interval": (
        {"intervals": IV_HEADER + "2,success,1,2,,,,,,\n", "severity": SEV_HEADER + "2,2,0.5\n"},
        "severity.csv", 2, "interval 2, which does not exist",
    ),
    "severity for an episode without intervals": (
        {"severity": SEV_HEADER + "2,1,0.5\n"},
        "severity.csv", 2, "no intervals.csv row",
    ),
    "duplicated episode row": (
        {"failures": FAIL_HEADER + "1,,1,\n2,,1,\n1,,2,\n"},
        "failures.csv", 4, "appears twice in the file (first on line 2)",
    ),
    "duplicated severity row": (
        {"intervals": IV_HEADER + "2,success,1,2,,,,,,\n",
         "severity": SEV_HEADER + "2,1,0.5\n2,1,0.7\n"},
        "severity.csv", 3, "given twice (first on line 2)",
    ),
    "bad outcome word": (
        {"intervals": IV_HEADER + "2,fail,,,,,,,1,\n"},
        "intervals.csv", 2, "outcome 'fail' is not one of success, failure",
    ),
    "blank outcome": (
        {"intervals": IV_HEADER + "2,,,,,,,,1,\n"},
        "intervals.csv", 2, "outcome blank is not one of",
    ),
    "non-numeric time": (
        {"failures": FAIL_HEADER + "1,abc,1,\n"},
        "failures.csv", 2, "t_fail 'abc' is not a number",
    ),
    "non-numeric episode": (
        {"failures": FAIL_HEADER + "one,,1,\n"},
        "failures.csv", 2, "episode 'one' is not an integer",
    ),
    "non-numeric stages_done": (
        {"failures": FAIL_HEADER + "1,,two,\n"},
        "failures.csv", 2, "stages_done 'two' is not an integer",
    ),
    "missing header column": (
        {"severity": "episode,severity\n2,0.5\n"},
        "severity.csv", 1, "missing required column(s) interval",
    ),
    "unknown header column": (
        {"failures": "episode,t_fail,stage_done,reason\n1,,1,\n"},
        "failures.csv", 1, "unknown column 'stage_done'",
    ),
    "repeated header column": (
        {"failures": "episode,reason,reason\n1,a,b\n"},
        "failures.csv", 1, "column 'reason' appears twice",
    ),
    "failure row for a success in intervals.csv": (
        {"failures": FAIL_HEADER + "2,5,1,\n", "intervals": IV_HEADER + "2,success,,,,,,,,\n"},
        "failures.csv", 2, "failure row for a successful episode (intervals.csv line 2 says",
    ),
    "failure row for a success the dataset records": (
        {"failures": FAIL_HEADER + "3,5,1,\n"},
        "failures.csv", 2, "failure row for a successful episode (the dataset records success)",
    ),
    "success row for a failure the dataset records": (
        {"intervals": IV_HEADER + "5,success,,,,,,,,\n"},
        "intervals.csv", 2, "success row for a failed episode (the dataset records failure)",
    ),
    "no header line": (
        {"failures": "1,5,2,two patties\n"},
        "failures.csv", 1, "has no header line",
    ),
    "stages_done outside [0, n_stages]": (
        {"failures": FAIL_HEADER + "1,,7,\n"},
        "failures.csv", 2, "stages_done 7 is outside 0 to 6",
    ),
    "stages_done for a success": (
        {"intervals": IV_HEADER + "2,success,,,,,,,3,\n"},
        "intervals.csv", 2, "stages_done is given for a successful episode",
    ),
    "stages_done disagreement": (
        {"failures": FAIL_HEADER + "2,5,1,\n", "intervals": IV_HEADER + "2,failure,1,2,,,,,3,\n"},
        "failures.csv", 2, "stages_done 1 disagrees with intervals.csv line 2 (3)",
    ),
    "unmatched reason": (
        {"failures": FAIL_HEADER + "1,5,,robot froze\n"},
        "failures.csv", 2, "reason 'robot froze' names no stage",
    ),
    "ambiguous reason": (
        {"intervals": IV_HEADER + "2,failure,1,2,,,,,,patty on cheese\n"},
        "intervals.csv", 2, "names several stages",
    ),
    "no stages_done and no reason": (
        {"failures": FAIL_HEADER + "1,5,,\n"},
        "failures.csv", 2, "no reason to read it from",
    ),
    "unquoted comma": (
        {"failures": FAIL_HEADER + "1,5,,two patties, then stuck\n"},
        "failures.csv", 2, "put a reason that contains a comma in double quotes",
    ),
}
# fmt: on


@pytest.mark.parametrize(("tables", "file", "line", "phrase"), BAD_ROWS.values(), ids=BAD_ROWS)
def test_each_bad_row_is_its_own_error(tmp_path, tables, file, line, phrase):
    found = problems(write_tables(tmp_path / "ann", **tables))
    assert len(found) == 1, found
    assert found[0].file == str(tmp_path / "ann" / file)
    assert found[0].line == line
    assert phrase in found[0].message


def test_problem_names_file_line_and_episode(tmp_path):
    write_tables(tmp_path / "annotations", failures=FAIL_HEADER + "2,,1,\n1,80.0,2,\n")
    (problem,) = problems(tmp_path / "annotations")
    assert problem.episode == 1
    assert str(problem) == (
        f"{tmp_path / 'annotations' / 'failures.csv'}:3: episode 1: "
        "t_fail 80.0 s is outside the episode (0 to 73.5 s)"
    )
    assert str(Problem("a.csv", None, None, "is not UTF-8")) == "a.csv: is not UTF-8"


def test_unmatched_reason_names_the_episode_unless_stages_done_is_given(tmp_path):
    directory = write_tables(tmp_path, failures=FAIL_HEADER + "1,5,,robot froze\n")
    (problem,) = problems(directory)
    assert problem.episode == 1 and "fill in stages_done" in problem.message
    write_tables(tmp_path, failures=FAIL_HEADER + "1,5,3,robot froze\n")
    assert read(directory).episodes[1].stages_done == 3


def test_all_problems_in_all_files_are_reported_together(tmp_path):
    directory = write_tables(
        tmp_path,
        failures=FAIL_HEADER + "1,80,,\n99,1,1,\n",
        intervals=IV_HEADER + "2,success,1,5,4,6,,,,\n4,maybe,,,,,,,,\n",
        severity=SEV_HEADER + "2,1,2\n",
    )
    with pytest.raises(AnnotationError) as e:
        read(directory)
    where = [(Path(p.file).name, p.line) for p in e.value.problems]
    assert where == [
        ("failures.csv", 2),
        ("failures.csv", 3),
        ("intervals.csv", 2),
        ("intervals.csv", 3),
        ("severity.csv", 2),
    ]
    assert str(e.value).splitlines() == [str(p) for p in e.value.problems]


def test_tolerates_bom_whitespace_blank_lines_and_quoted_commas(tmp_path):
    text = (
        "\ufeff Episode , t_fail ,stages_done, reason \n"
        "\n"
        '  1 , 12.5 , , "two patties, then it stopped" \n'
        " , , , \n"
        "2,3,,couldn\u2019t pick lettuce\n"
    )
    (tmp_path / "failures.csv").write_text(text, encoding="utf-8")
    (tmp_path / "intervals.csv").write_text("episode,outcome\n4, Success \n", encoding="utf-8")
    got = read(tmp_path).episodes
    assert got[1] == EpisodeAnnotation(1, "failure", 1, 12.5, (), "two patties, then it stopped")
    assert got[2].stages_done == 4
    assert got[4].outcome == "success"
    # Line numbers count the blank lines too.
    (tmp_path / "failures.csv").write_text(text + "\n7,1,1,\n", encoding="utf-8")
    (problem,) = problems(tmp_path)
    assert problem.line == 7


def test_merging_the_three_tables(tmp_path):
    directory = write_tables(
        tmp_path,
        failures=FAIL_HEADER + "2,21.5,,couldn't pick lettuce\n",
        intervals=IV_HEADER + "2,failure,10,12,20,30,,,,dropped lettuce\n"
        "1,success,5,6.5,,,,,,patty slipped but was regrasped\n",
        severity=SEV_HEADER + "2,2,1\n1,1,0.4\n",
    )
    got = read(directory).episodes
    assert got[2] == EpisodeAnnotation(
        2, "failure", 4, 21.5, (Interval(10, 12), Interval(20, 30, 1.0)), "couldn't pick lettuce"
    )
    assert got[1] == EpisodeAnnotation(
        1, "success", None, None, (Interval(5, 6.5, 0.4),), "patty slipped but was regrasped"
    )


def test_a_blank_stages_done_is_taken_from_the_other_table(tmp_path):
    directory = write_tables(
        tmp_path,
        failures=FAIL_HEADER + "2,5,,robot froze\n",
        intervals=IV_HEADER + "2,failure,1,2,,,,,3,\n",
    )
    assert read(directory).episodes[2].stages_done == 3


def test_outcome_resolution(tmp_path):
    directory = write_tables(tmp_path, failures=FAIL_HEADER + "2,,1,\n")
    episodes = {**EPISODES, 6: EpisodeInfo(6, 10.0)}
    got = read(directory, episodes)
    assert got.episodes[2].outcome == "failure"  # the tables
    assert got.episodes[3] == EpisodeAnnotation(3, "success")  # EpisodeInfo.outcome
    assert got.episodes[0] == EpisodeAnnotation(0, "success")  # the expert default
    # A failure known only from the dataset: its stage count is unknown.
    assert got.episodes[5] == EpisodeAnnotation(5, "failure", stages_done=None)
    assert got.unknown == (1, 4, 6)
    assert set(got.episodes) == {0, 2, 3, 5}

    custom = read(directory, episodes, default_outcome_by_source={"hil": "success"})
    assert custom.unknown == (0, 1, 6)
    with pytest.raises(ValueError, match="default outcome 'ok'"):
        read(directory, episodes, default_outcome_by_source={"hil": "ok"})


def test_an_empty_directory_has_no_rows(tmp_path):
    got = read(tmp_path / "missing")
    assert got.episodes == {
        0: EpisodeAnnotation(0, "success"),
        3: EpisodeAnnotation(3, "success"),
        5: EpisodeAnnotation(5, "failure"),
    }
    assert got.unknown == (1, 2, 4)


ANNOTATIONS = {
    1: EpisodeAnnotation(1, "failure", 2, 33.3, (), "scratching cheese"),
    2: EpisodeAnnotation(
        2,
        "failure",
        4,
        None,
        (Interval(0.1, 1 / 3, 0.25), Interval(1 / 3, 7.0), Interval(20.0, 30.0, 1.0)),
        'couldn\'t pick "lettuce", twice',
    ),
    3: EpisodeAnnotation(3, "success", intervals=(Interval(2.0, 4.5, 0.5),), reason="recovered"),
    4: EpisodeAnnotation(4, "success"),
}


def test_round_trip(tmp_path):
    write_annotations(tmp_path / "new", ANNOTATIONS, EPISODES, SANDWICH)
    got = read(tmp_path / "new")
    assert {ep: got.episodes[ep] for ep in ANNOTATIONS} == ANNOTATIONS
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == [
        "failures.csv",
        "intervals.csv",
        "severity.csv",
    ]


@settings(max_examples=30, deadline=None)
@given(
    times=st.lists(st.floats(0, 30, allow_nan=False), min_size=0, max_size=6, unique=True),
    severity=st.floats(0, 1),
    t_fail=st.none() | st.floats(0, 30),
    stages_done=st.integers(0, 6),
)
def test_round_trip_of_any_valid_annotation(times, severity, t_fail, stages_done):
    edges = sorted(times)[: len(times) // 2 * 2]
    intervals = tuple(
        Interval(a, b, severity) for a, b in zip(edges[::2], edges[1::2], strict=True)
    )
    annotation = EpisodeAnnotation(2, "failure", stages_done, t_fail, intervals, "x")
    with tempfile.TemporaryDirectory() as directory:
        write_annotations(directory, {2: annotation}, EPISODES, SANDWICH)
        assert read(directory).episodes[2] == annotation


@pytest.mark.parametrize(
    ("bad", "file", "phrase"),
    [
        (EpisodeAnnotation(9, "failure", 1), "failures.csv", "not in the dataset"),
        (
            EpisodeAnnotation(2, "success", t_fail=3.0),
            "failures.csv",
            "failure row for a successful",
        ),
        (EpisodeAnnotation(2, "failure", 9), "failures.csv", "stages_done 9 is outside"),
        (EpisodeAnnotation(2, "failure", 1, 99.0), "failures.csv", "outside the episode"),
        (EpisodeAnnotation(2, "won", 1), "intervals.csv", "outcome 'won'"),
        (
            EpisodeAnnotation(2, "success", intervals=[Interval(i, i + 0.5) for i in range(4)]),
            "intervals.csv",
            "more than three intervals",
        ),
        (
            EpisodeAnnotation(2, "success", intervals=(Interval(1, 3), Interval(2, 4))),
            "intervals.csv",
            "overlapping",
        ),
        (
            EpisodeAnnotation(2, "success", intervals=(Interval(1, 2, 1.5),)),
            "severity.csv",
            "outside [0, 1]",
        ),
        (EpisodeAnnotation(2, "failure", None, reason="froze"), "failures.csv", "names no stage"),
    ],
)
def test_a_bad_write_changes_nothing(tmp_path, bad, file, phrase):
    write_annotations(tmp_path, ANNOTATIONS, EPISODES, SANDWICH)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(AnnotationError) as e:
        write_annotations(tmp_path, {**ANNOTATIONS, bad.episode: bad}, EPISODES, SANDWICH)
    assert any(Path(p.file).name == file and phrase in p.message for p in e.value.problems), str(
        e.value
    )
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_a_bad_write_reports_every_problem_and_creates_nothing(tmp_path):
    bad = {
        1: EpisodeAnnotation(2, "failure", 1),
        3: EpisodeAnnotation(3, "failure", 1),
        9: EpisodeAnnotation(9, "success"),
    }
    with pytest.raises(AnnotationError) as e:
        write_annotations(tmp_path / "ann", bad, EPISODES, SANDWICH)
    messages = str(e.value)
    assert "keyed 1 but the annotation says episode 2" in messages
    assert "failure row for a successful episode (the dataset records success)" in messages
    assert "episode 9: not in the dataset" in messages
    assert not (tmp_path / "ann").exists()


def test_a_write_replaces_all_three_tables(tmp_path):
    write_annotations(tmp_path, ANNOTATIONS, EPISODES, SANDWICH)
    write_annotations(tmp_path, {4: EpisodeAnnotation(4, "success")}, EPISODES, SANDWICH)
    got = read(tmp_path)
    assert got.unknown == (1, 2)
    assert (tmp_path / "severity.csv").read_text() == "episode,interval,severity\n"


def test_the_documented_examples_read_as_documented(tmp_path):
    docs = (Path(__file__).resolve().parents[1] / "docs" / "annotations.md").read_text()
    blocks = re.findall(r"```(csv|toml)\n(.*?)```", docs, re.S)
    csvs = [text for kind, text in blocks if kind == "csv"]
    write_tables(tmp_path, failures=csvs[0], intervals=csvs[1], severity=csvs[2])
    episodes = {ep: EpisodeInfo(ep, 73.5) for ep in (12, 17, 23, 31, 32)}
    got = read_annotations(tmp_path, episodes, SANDWICH).episodes
    assert got[12] == EpisodeAnnotation(
        12,
        "failure",
        4,
        51.5,
        (Interval(40, 44.5), Interval(50, 73.5, 1.0)),
        "couldn't pick lettuce",
    )
    assert [got[ep].stages_done for ep in (17, 23)] == [1, 2]
    assert got[31].intervals == (Interval(12, 15.5, 0.4),)
    assert got[32] == EpisodeAnnotation(32, "success")
    (toml,) = [text for kind, text in blocks if kind == "toml"]
    (tmp_path / "task.toml").write_text(toml)
    assert load_task(tmp_path / "task.toml").match("knocked it over") == 0


# ---------------------------------------------------------------------- takeover flags


@pytest.mark.parametrize(
    ("flag", "expected"),
    [
        ([], []),
        ([0, 0, 0, 0], []),
        ([1, 1, 1, 1], [(0.0, 2.5)]),
        ([0, 1, 1, 0, 1], [(0.5, 1.5), (2.0, 2.5)]),
        ([1, 0, 0, 1, 0], [(0.0, 0.5), (1.5, 2.0)]),
        ([False, False, True, False, False], [(1.0, 1.5)]),
    ],
)
def test_takeover_segments(flag, expected):
    t = np.arange(len(flag)) * 0.5
    assert takeover_segments(np.array(flag, dtype=bool), t, end_s=2.5) == expected


def test_takeover_segments_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="one length"):
        takeover_segments([True, False], [0.0], 1.0)
    with pytest.raises(ValueError, match="increase strictly"):
        takeover_segments([True, False], [0.5, 0.0], 1.0)


def test_a_write_cut_off_before_its_renames_leaves_the_old_tables(tmp_path, monkeypatch):
    from vfjax.formats import atomic

    write_annotations(tmp_path, ANNOTATIONS, EPISODES, SANDWICH)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def disk_full(pairs):
        raise OSError("disk full")

    monkeypatch.setattr(atomic, "replace_files", disk_full)
    with pytest.raises(OSError, match="disk full"):
        write_annotations(tmp_path, {4: EpisodeAnnotation(4, "success")}, EPISODES, SANDWICH)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no .tmp left either
