"""The annotation tables: failures.csv, intervals.csv and severity.csv (docs/annotations.md).

Reading and writing share one validator: a table is parsed into rows of text cells, the rows are
checked against the dataset's episodes and the task's stages, and every problem found in any file is
collected before one AnnotationError reports them all. The writer builds the rows it would write and
runs them through the same validator, so what it writes always reads back.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from vfjax.formats import atomic
from vfjax.formats.errors import VfError
from vfjax.formats.stages import StageMatchError, TaskStages

OUTCOMES = ("success", "failure")
# The outcome of an intervals.csv row not annotated yet (what `vf annotations init` writes): the
# row is read as if it were absent, so the episode's outcome is the dataset's or stays unknown.
UNKNOWN = "unknown"
# An optional intervals.csv column: the episode's length as the template was written. When given
# it must match the dataset's (within DURATION_TOL_S), which catches a table of another dataset.
DURATION_COLUMN = "duration_s"
DURATION_TOL_S = 0.05
MAX_INTERVALS = 3
FAILURES_CSV, INTERVALS_CSV, SEVERITY_CSV = "failures.csv", "intervals.csv", "severity.csv"
PAIR_COLUMNS = tuple(f"{end}_{j}" for j in range(1, MAX_INTERVALS + 1) for end in ("start", "end"))
FAILURES_COLUMNS = ("episode", "t_fail", "stages_done", "reason")
INTERVALS_COLUMNS = ("episode", "outcome", *PAIR_COLUMNS, "stages_done", "reason")
TEMPLATE_COLUMNS = ("episode", "outcome", DURATION_COLUMN, *PAIR_COLUMNS, "stages_done", "reason")
SEVERITY_COLUMNS = ("episode", "interval", "severity")
# Columns a file must have; the others may be left out of a hand-written file and read as blank.
_REQUIRED = {
    FAILURES_CSV: ("episode",),
    INTERVALS_CSV: ("episode", "outcome"),
    SEVERITY_CSV: SEVERITY_COLUMNS,
}
_KNOWN = {
    FAILURES_CSV: FAILURES_COLUMNS,
    INTERVALS_CSV: (*INTERVALS_COLUMNS, DURATION_COLUMN),
    SEVERITY_CSV: SEVERITY_COLUMNS,
}
_PAIR = re.compile(r"(start|end)_([1-9]\d*)")
DEFAULT_OUTCOME_BY_SOURCE: Mapping[str, str] = MappingProxyType({"expert": "success"})
# Where an episode came from: the sampler's groups and the default outcome depend on it.
SOURCES = ("expert", "rollout", "hil")
ANNOTATIONS_DIR = "annotations"  # a dataset's annotation tables, beside meta/ and data/
# The per-episode table `vf sim` writes beside the annotation tables (episode, outcome, source,
# kind); extraction takes each episode's source from it (read_episode_sources).
EPISODE_SOURCES_CSV = "episodes.csv"


@dataclass(frozen=True)
class EpisodeInfo:
    """What the dataset or feature store knows about an episode."""

    episode: int
    duration_s: float  # frames / fps
    outcome: str | None = None  # "success" | "failure" | None when the dataset records none
    source: str | None = None  # "expert" | "rollout" | "hil" | None


@dataclass(frozen=True)
class Interval:
    start_s: float
    end_s: float  # half-open [start_s, end_s)
    severity: float = 0.0  # in [0, 1]; 0 = no V_mc dip (an interval without a severity row)


@dataclass(frozen=True)
class EpisodeAnnotation:
    episode: int
    outcome: str  # "success" | "failure"
    # s_fail, the number of completed stages. Set for annotated failures; None for successes and for
    # failures known only from the dataset's outcome, with no failures.csv or intervals.csv row.
    stages_done: int | None = None
    t_fail: float | None = None  # single-point failure time in seconds, if given
    intervals: tuple[Interval, ...] = ()  # at most three, in time order, not overlapping
    reason: str = ""

    def __post_init__(self):
        object.__setattr__(self, "intervals", tuple(self.intervals))


@dataclass(frozen=True)
class Problem:
    file: str
    line: int | None  # 1-based line in the CSV; the header is line 1
    episode: int | None
    message: str

    def __str__(self):
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        episode = "" if self.episode is None else f"episode {self.episode}: "
        return f"{where}: {episode}{self.message}"


class AnnotationError(VfError):
    """Every problem found in a set of annotation tables, one per line."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(map(str, self.problems)))

    def cli_message(self) -> str:
        if len(self.problems) == 1:
            return str(self)
        return f"{len(self.problems)} annotation problem(s):\n{self}"


@dataclass(frozen=True)
class AnnotationSet:
    episodes: dict[int, EpisodeAnnotation]  # every episode whose outcome is known
    unknown: tuple[int, ...]  # episodes whose outcome is not known: reported and left out


def _seconds(x: float) -> str:
    return repr(round(x, 3))


@dataclass
class _Row:
    """One CSV row under validation; its parse methods record problems instead of raising."""

    file: str
    line: int
    cells: dict[str, str]
    problems: list[Problem]
    episode: int | None = None
    ok: bool = True  # false once a problem is recorded, so later checks do not pile onto it

    def problem(self, message: str) -> None:
        self.problems.append(Problem(self.file, self.line, self.episode, message))
        self.ok = False

    def integer(self, column: str, *, required: bool = False) -> int | None:
        text = self.cells.get(column, "")
        if not text:
            if required:
                self.problem(f"{column} is blank")
            return None
        try:
            return int(text)
        except ValueError:
            self.problem(f"{column} {text!r} is not an integer")
            return None

    def number(self, column: str, *, required: bool = False) -> float | None:
        text = self.cells.get(column, "")
        if not text:
            if required:
                self.problem(f"{column} is blank")
            return None
        try:
            value = float(text)
        except ValueError:
            self.problem(f"{column} {text!r} is not a number")
            return None
        if not math.isfinite(value):
            self.problem(f"{column} {text!r} is not a finite number")
            return None
        return value

    def time(self, column: str, duration_s: float) -> float | None:
        t = self.number(column)
        if t is not None and not 0.0 <= t <= duration_s:
            self.problem(
                f"{column} {_seconds(t)} s is outside the episode (0 to {_seconds(duration_s)} s)"
            )
            return None
        return t

    def stages_done(self, task: TaskStages) -> int | None:
        count = self.integer("stages_done")
        if count is not None and not 0 <= count <= task.n_stages:
            self.problem(
                f"stages_done {count} is outside 0 to {task.n_stages} "
                f"(task {task.name!r} has {task.n_stages} stages)"
            )
            return None
        return count


@dataclass
class _Failure:  # a parsed failures.csv row
    row: _Row
    t_fail: float | None
    stages_done: int | None
    reason: str


@dataclass
class _Outcome:  # a parsed intervals.csv row
    row: _Row
    outcome: str | None
    pairs: list[tuple[float, float]]
    stages_done: int | None
    reason: str
    severity: dict[int, float] = field(default_factory=dict)


def _read_csv(path: Path, label: str, problems: list[Problem]) -> list[_Row]:
    """The rows of one table as stripped text cells; header problems are recorded, not raised."""
    if not path.exists():
        return []
    return _parse_csv(path.read_bytes(), path.name, label, problems)


def _parse_csv(data: bytes, name: str, label: str, problems: list[Problem]) -> list[_Row]:
    """`_read_csv` of a table's bytes (`name`: failures.csv, intervals.csv or severity.csv)."""

    def problem(line: int | None, message: str) -> None:
        problems.append(Problem(label, line, None, message))

    try:
        text = data.decode("utf-8-sig")  # -sig: spreadsheets often write a BOM
    except UnicodeDecodeError as e:
        problem(None, f"is not UTF-8 text ({e.reason} at byte {e.start})")
        return []
    text = text.replace("\r\n", "\n").replace("\r", "\n")  # as reading in text mode does
    known = _KNOWN[name]
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True)
    header: list[str] | None = None
    rows: list[_Row] = []
    try:
        for raw in reader:
            cells = [cell.strip() for cell in raw]
            line = reader.line_num
            if not any(cells):
                continue
            if header is None:
                header = [cell.lower() for cell in cells]
                if not set(header) & set(known):
                    problem(
                        line, f"has no header line (it must name the columns: {','.join(known)})"
                    )
                    return []
                before = len(problems)
                for column in sorted({c for c in header if header.count(c) > 1}):
                    problem(line, f"column {column!r} appears twice in the header")
                for column in header:
                    if column not in known and not (
                        name == INTERVALS_CSV and _PAIR.fullmatch(column)
                    ):
                        problem(line, f"unknown column {column!r} (columns: {', '.join(known)})")
                if missing := [c for c in _REQUIRED[name] if c not in header]:
                    problem(line, f"missing required column(s) {', '.join(missing)} in the header")
                if len(problems) > before:
                    return []  # without a sound header no row can be read
            elif len(cells) > len(header):
                problem(
                    line,
                    f"row has {len(cells)} fields but the header has {len(header)} "
                    "(put a reason that contains a comma in double quotes)",
                )
            else:
                rows.append(_Row(label, line, dict(zip(header, cells, strict=False)), problems))
    except csv.Error as e:
        problem(reader.line_num, f"is not valid CSV: {e}")
        return []
    return rows


def _not_in_dataset(episodes: Mapping[int, EpisodeInfo]) -> str:
    span = f", numbered {min(episodes)} to {max(episodes)}" if episodes else ""
    return f"not in the dataset ({len(episodes)} episodes{span})"


def _episode(row: _Row, episodes: Mapping[int, EpisodeInfo], seen: dict[int, int]) -> int | None:
    """The row's episode, if it is a known one seen for the first time in this file."""
    episode = row.integer("episode", required=True)
    if episode is None:
        return None
    row.episode = episode
    if episode not in episodes:
        row.problem(_not_in_dataset(episodes))
        return None
    if episode in seen:
        row.problem(f"appears twice in the file (first on line {seen[episode]})")
        return None
    seen[episode] = row.line
    return episode


def _parse_failures(rows, episodes, task) -> dict[int, _Failure]:
    out: dict[int, _Failure] = {}
    seen: dict[int, int] = {}
    for row in rows:
        episode = _episode(row, episodes, seen)
        if episode is None:
            continue
        t_fail = row.time("t_fail", episodes[episode].duration_s)
        out[episode] = _Failure(row, t_fail, row.stages_done(task), row.cells.get("reason", ""))
    return out


def _parse_pairs(row: _Row, duration_s: float) -> list[tuple[float, float]]:
    given = sorted({int(m[2]) for c in row.cells if (m := _PAIR.fullmatch(c)) and row.cells[c]})
    if given and given[-1] > MAX_INTERVALS:
        row.problem(
            f"more than three intervals (interval {given[-1]} is given; at most {MAX_INTERVALS})"
        )
        return []
    if given and given != list(range(1, len(given) + 1)):
        blank = min(set(range(1, given[-1] + 1)) - set(given))
        row.problem(
            f"interval {given[-1]} is given but interval {blank} is blank (fill pairs from 1)"
        )
        return []
    pairs: list[tuple[float, float]] = []
    previous = 0  # the number of the last interval kept, for messages
    for j in given:
        start, end = f"start_{j}", f"end_{j}"
        if not row.cells.get(start) or not row.cells.get(end):
            have, lack = (start, end) if row.cells.get(start) else (end, start)
            row.problem(f"interval {j} has {have} but no {lack} (a pair needs both ends)")
            continue
        t0, t1 = row.time(start, duration_s), row.time(end, duration_s)
        if t0 is None or t1 is None:
            continue
        if t1 <= t0:
            row.problem(
                f"interval {j}: end {_seconds(t1)} s is before or at its start {_seconds(t0)} s"
            )
            continue
        if pairs and t0 < pairs[-1][1]:
            p0, p1 = pairs[-1]
            if t0 < p0:
                row.problem(
                    f"interval {j} starts before interval {previous} (list intervals in time order)"
                )
            else:
                row.problem(
                    f"overlapping intervals: interval {j} ({_seconds(t0)} to {_seconds(t1)} s) "
                    f"overlaps interval {previous} ({_seconds(p0)} to {_seconds(p1)} s)"
                )
            continue
        pairs.append((t0, t1))
        previous = j
    return pairs


def _parse_intervals(rows, episodes, task) -> dict[int, _Outcome]:
    out: dict[int, _Outcome] = {}
    seen: dict[int, int] = {}
    for row in rows:
        episode = _episode(row, episodes, seen)
        if episode is None:
            continue
        duration_s = episodes[episode].duration_s
        recorded = row.number(DURATION_COLUMN)
        if recorded is not None and abs(recorded - duration_s) > DURATION_TOL_S:
            row.problem(
                f"{DURATION_COLUMN} {_seconds(recorded)} s does not match the episode's "
                f"{_seconds(duration_s)} s (a table written for another dataset?)"
            )
        word = row.cells.get("outcome", "").lower()
        if word == UNKNOWN:
            filled = [c for c in (*PAIR_COLUMNS, "stages_done") if row.cells.get(c)]
            if filled:
                row.problem(
                    f"outcome unknown, but {', '.join(filled)} filled in "
                    "(set the outcome to success or failure)"
                )
            continue  # not annotated yet: as if the row were absent
        outcome = word if word in OUTCOMES else None
        if outcome is None:
            shown = repr(row.cells.get("outcome", "")) if word else "blank"
            row.problem(
                f"outcome {shown} is not one of {', '.join(OUTCOMES)} (or {UNKNOWN}, not yet "
                "annotated)"
            )
        pairs = _parse_pairs(row, duration_s)
        stages_done = row.stages_done(task)
        if outcome == "success" and stages_done is not None:
            row.problem(
                "stages_done is given for a successful episode (it counts a failure's stages)"
            )
        out[episode] = _Outcome(row, outcome, pairs, stages_done, row.cells.get("reason", ""))
    return out


def _parse_severity(rows, episodes, outcomes: dict[int, _Outcome]) -> None:
    seen: dict[tuple[int, int], int] = {}
    for row in rows:
        episode = row.integer("episode", required=True)
        row.episode = episode
        if episode is not None and episode not in episodes:
            row.problem(_not_in_dataset(episodes))
        j, severity = row.integer("interval", required=True), row.number("severity", required=True)
        if severity is not None and not 0.0 <= severity <= 1.0:
            row.problem(f"severity {severity!r} is outside [0, 1]")
        if j is not None and j < 1:
            row.problem(f"interval {j} is not a 1-based interval number")
        if not row.ok:
            continue
        if (episode, j) in seen:
            row.problem(
                f"severity for interval {j} is given twice (first on line {seen[episode, j]})"
            )
            continue
        seen[episode, j] = row.line
        target = outcomes.get(episode)
        if target is None:
            row.problem(f"severity for interval {j}, but the episode has no {INTERVALS_CSV} row")
        elif target.row.ok and j > len(target.pairs):
            row.problem(
                f"severity for interval {j}, which does not exist: {INTERVALS_CSV} line "
                f"{target.row.line} gives {len(target.pairs)} interval(s)"
            )
        else:
            target.severity[j] = severity


def _stages_done(failure, outcome, task: TaskStages) -> int | None:
    """A failure's stages_done: the one its rows give, else read from the failures.csv reason,
    else from the intervals.csv reason."""
    rows = [r for r in (failure, outcome) if r is not None]
    given = [r for r in rows if r.stages_done is not None]
    if len(given) == 2 and given[0].stages_done != given[1].stages_done:
        failure.row.problem(
            f"stages_done {failure.stages_done} disagrees with {INTERVALS_CSV} line "
            f"{outcome.row.line} ({outcome.stages_done})"
        )
        return None
    if given:
        return given[0].stages_done
    with_reason = [r for r in rows if r.reason]
    if not with_reason:
        rows[0].row.problem("stages_done is blank and there is no reason to read it from")
        return None
    try:
        return task.match(with_reason[0].reason)
    except StageMatchError as e:
        with_reason[0].row.problem(f"{e}; fill in stages_done")
        return None


def _merge(
    episode: int,
    failure: _Failure | None,
    outcome: _Outcome | None,
    recorded: str | None,
    task: TaskStages,
) -> EpisodeAnnotation | None:
    """One episode's rows as an annotation, or None after recording why they do not fit together."""
    if not all(r.row.ok for r in (failure, outcome) if r is not None):
        return None  # already reported; checking further would only repeat it
    word = outcome.outcome if outcome is not None else "failure"
    if failure is not None and outcome is not None and word == "success":
        failure.row.problem(
            f"failure row for a successful episode "
            f"({INTERVALS_CSV} line {outcome.row.line} says success)"
        )
        return None
    if recorded is not None and recorded != word:
        which = "failure row for a successful" if word == "failure" else "success row for a failed"
        (failure or outcome).row.problem(f"{which} episode (the dataset records {recorded})")
        return None
    stages_done = None
    if word == "failure" and (stages_done := _stages_done(failure, outcome, task)) is None:
        return None
    intervals = ()
    if outcome is not None:
        severity = outcome.severity
        intervals = tuple(
            Interval(t0, t1, severity.get(j, 0.0)) for j, (t0, t1) in enumerate(outcome.pairs, 1)
        )
    reasons = [r.reason for r in (failure, outcome) if r is not None and r.reason]
    return EpisodeAnnotation(
        episode=episode,
        outcome=word,
        stages_done=stages_done,
        t_fail=failure.t_fail if failure is not None else None,
        intervals=intervals,
        reason=reasons[0] if reasons else "",
    )


def _resolve(
    tables: Mapping[str, list[_Row]],
    episodes: Mapping[int, EpisodeInfo],
    task: TaskStages,
    default_outcome_by_source: Mapping[str, str],
    problems: list[Problem],
) -> AnnotationSet:
    failures = _parse_failures(tables[FAILURES_CSV], episodes, task)
    outcomes = _parse_intervals(tables[INTERVALS_CSV], episodes, task)
    _parse_severity(tables[SEVERITY_CSV], episodes, outcomes)
    annotated: dict[int, EpisodeAnnotation] = {}
    unknown = []
    for episode, info in sorted(episodes.items()):
        if episode in failures or episode in outcomes:
            merged = _merge(
                episode, failures.get(episode), outcomes.get(episode), info.outcome, task
            )
            if merged is not None:
                annotated[episode] = merged
            continue
        word = info.outcome or (default_outcome_by_source.get(info.source) if info.source else None)
        if word is None:
            unknown.append(episode)
        else:
            annotated[episode] = EpisodeAnnotation(episode, word)
    return AnnotationSet(annotated, tuple(unknown))


def _check_inputs(episodes: Mapping[int, EpisodeInfo], defaults: Mapping[str, str]) -> None:
    # These come from code, not from a hand-edited file, so a bad one is a plain ValueError.
    for episode, info in episodes.items():
        if info.outcome not in (None, *OUTCOMES):
            raise ValueError(
                f"episode {episode}: EpisodeInfo.outcome {info.outcome!r} is not one of {OUTCOMES}"
            )
    for source, word in defaults.items():
        if word not in OUTCOMES:
            raise ValueError(
                f"default outcome {word!r} for source {source!r} is not one of {OUTCOMES}"
            )


def read_annotations(
    directory: str | Path,
    episodes: Mapping[int, EpisodeInfo],
    task: TaskStages,
    *,
    default_outcome_by_source: Mapping[str, str] = DEFAULT_OUTCOME_BY_SOURCE,
) -> AnnotationSet:
    """Read and validate an annotation directory; AnnotationError lists every problem in it.

    An episode's outcome comes from the tables, else from EpisodeInfo.outcome, else from
    default_outcome_by_source[source]; episodes with none are listed in AnnotationSet.unknown.
    """
    _check_inputs(episodes, default_outcome_by_source)
    directory = Path(directory)
    problems: list[Problem] = []
    tables = {
        name: _read_csv(directory / name, str(directory / name), problems)
        for name in (FAILURES_CSV, INTERVALS_CSV, SEVERITY_CSV)
    }
    result = _resolve(tables, episodes, task, default_outcome_by_source, problems)
    if problems:
        raise AnnotationError(sorted(problems, key=_order))
    return result


def check_tables(
    directory: str | Path,
    tables: Mapping[str, bytes | None],
    episodes: Mapping[int, EpisodeInfo],
    task: TaskStages,
    *,
    default_outcome_by_source: Mapping[str, str] = DEFAULT_OUTCOME_BY_SOURCE,
) -> tuple[AnnotationSet, list[Problem]]:
    """`read_annotations`' validator on tables held in memory, without raising.

    `tables` maps failures.csv, intervals.csv and severity.csv to a file's bytes (None or absent:
    no such file); problems name the files as if they were in `directory`. Returns the
    annotations of the episodes whose rows are sound and every problem, in file and line order,
    that `read_annotations` would raise for the same files (`vf annotate` checks an edit so
    before writing it).
    """
    _check_inputs(episodes, default_outcome_by_source)
    directory = Path(directory)
    problems: list[Problem] = []
    rows = {
        name: []
        if tables.get(name) is None
        else _parse_csv(tables[name], name, str(directory / name), problems)
        for name in (FAILURES_CSV, INTERVALS_CSV, SEVERITY_CSV)
    }
    result = _resolve(rows, episodes, task, default_outcome_by_source, problems)
    return result, sorted(problems, key=_order)


def _order(p: Problem):
    return (p.file, p.line or 0)


def _cell(value, *, seconds: bool = False) -> str:
    if value is None:
        return ""
    if seconds and not isinstance(value, bool):
        try:
            return repr(float(value))  # repr is the shortest text that reads back as the same float
        except (TypeError, ValueError):
            pass
    return str(value)


def _rows_to_write(
    annotations: Mapping[int, EpisodeAnnotation],
) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Every annotated episode gets an intervals.csv row (its outcome); every failure a failures.csv
    row (its t_fail); every interval with a non-zero severity a severity.csv row."""
    most = max((len(a.intervals) for a in annotations.values()), default=0)
    pair_columns = [
        f"{end}_{j}" for j in range(1, max(most, MAX_INTERVALS) + 1) for end in ("start", "end")
    ]
    failures, outcomes, severity = [], [], []
    for episode, a in sorted(annotations.items()):
        pairs = [_cell(t, seconds=True) for i in a.intervals for t in (i.start_s, i.end_s)]
        pairs += [""] * (len(pair_columns) - len(pairs))
        outcomes.append([str(episode), str(a.outcome), *pairs, _cell(a.stages_done), a.reason])
        if a.outcome != "success" or a.t_fail is not None:
            failures.append(
                [str(episode), _cell(a.t_fail, seconds=True), _cell(a.stages_done), a.reason]
            )
        for j, interval in enumerate(a.intervals, 1):
            if interval.severity != 0:
                severity.append([str(episode), str(j), _cell(interval.severity, seconds=True)])
    return {
        FAILURES_CSV: (list(FAILURES_COLUMNS), failures),
        INTERVALS_CSV: (["episode", "outcome", *pair_columns, "stages_done", "reason"], outcomes),
        SEVERITY_CSV: (list(SEVERITY_COLUMNS), severity),
    }


def write_annotations(
    directory: str | Path,
    annotations: Mapping[int, EpisodeAnnotation],
    episodes: Mapping[int, EpisodeInfo],
    task: TaskStages,
) -> None:
    """Write all three tables, replacing existing ones, only if they pass read_annotations' checks.

    Files go to temporary names in the same directory (`vfjax.formats.atomic.tmp_path`) and are
    renamed into place once all are written (`atomic.replace_files`), so a failure while writing
    leaves the old tables as they were and no temporary files behind.
    """
    _check_inputs(episodes, {})
    directory = Path(directory)
    problems = [
        Problem(
            str(directory), None, key, f"is keyed {key} but the annotation says episode {a.episode}"
        )
        for key, a in annotations.items()
        if key != a.episode
    ]
    tables = _rows_to_write(annotations)
    rows = {
        name: [
            _Row(str(directory / name), line, dict(zip(columns, cells, strict=True)), problems)
            for line, cells in enumerate(body, 2)
        ]
        for name, (columns, body) in tables.items()
    }
    _resolve(rows, episodes, task, {}, problems)
    if problems:
        raise AnnotationError(sorted(problems, key=_order))

    directory.mkdir(parents=True, exist_ok=True)
    written: list[tuple[Path, Path]] = []
    try:
        for name, (columns, body) in tables.items():
            tmp = atomic.tmp_path(directory / name)
            written.append((tmp, directory / name))
            with tmp.open("w", encoding="utf-8", newline="") as f:
                csv.writer(f, lineterminator="\n").writerows([columns, *body])
        atomic.replace_files(written)  # fsyncs each file, renames, then fsyncs the directory
    finally:
        for tmp, _ in written:
            tmp.unlink(missing_ok=True)


TASK_FILE = "task.toml"  # a task file beside the tables: the dataset's own stage vocabulary
SIM_RECORD = "sim.json"  # what `vf sim` writes beside its tables (it names a registered task)


def directory_task(directory: str | Path) -> TaskStages | None:
    """The task an annotation directory declares: its `task.toml`, else the registered task that
    `vf sim`'s record names; None when it declares none."""
    import json

    from vfjax.formats.stages import TASKS, load_task

    directory = Path(directory)
    if (directory / TASK_FILE).is_file():
        return load_task(directory / TASK_FILE)
    try:
        name = json.loads((directory / SIM_RECORD).read_text()).get("task")
    except (OSError, ValueError, AttributeError):
        return None
    return TASKS.get(name) if isinstance(name, str) else None


def write_template(directory: str | Path, episodes: Mapping[int, EpisodeInfo]) -> list[Path]:
    """Start the annotation tables of a dataset: intervals.csv with one row per episode (its
    `duration_s`, the outcome the dataset records or `unknown`, everything else blank to fill in)
    and failures.csv and severity.csv with their header only. Existing tables are never
    overwritten (AnnotationError names them); returns the files written."""
    _check_inputs(episodes, {})
    directory = Path(directory)
    names = (FAILURES_CSV, INTERVALS_CSV, SEVERITY_CSV)
    if existing := [n for n in names if (directory / n).exists()]:
        message = f"{', '.join(existing)} exist already; not overwritten (edit them instead)"
        raise AnnotationError([Problem(str(directory), None, None, message)])
    blank = [""] * (len(TEMPLATE_COLUMNS) - 3)
    body = [
        [str(e), info.outcome or UNKNOWN, _seconds(info.duration_s), *blank]
        for e, info in sorted(episodes.items())
    ]
    tables = {
        FAILURES_CSV: [list(FAILURES_COLUMNS)],
        INTERVALS_CSV: [list(TEMPLATE_COLUMNS), *body],
        SEVERITY_CSV: [list(SEVERITY_COLUMNS)],
    }
    directory.mkdir(parents=True, exist_ok=True)
    written: list[tuple[Path, Path]] = []
    try:
        for name, rows in tables.items():
            tmp = atomic.tmp_path(directory / name)
            written.append((tmp, directory / name))
            with tmp.open("w", encoding="utf-8", newline="") as f:
                csv.writer(f, lineterminator="\n").writerows(rows)
        atomic.replace_files(written)
    finally:
        for tmp, _ in written:
            tmp.unlink(missing_ok=True)
    return [final for _, final in written]


def takeover_segments(flag, t, end_s: float) -> list[tuple[float, float]]:
    """(t_start, t_end) for each contiguous run of True in a per-sample takeover flag.

    t_start is the run's first sample time; t_end the time of the first sample after it, or end_s
    when the run lasts to the end of the episode.
    """
    flag = np.asarray(flag).astype(bool)
    t = np.asarray(t, dtype=np.float64)
    if flag.ndim != 1 or flag.shape != t.shape:
        raise ValueError(
            f"flag and t must be 1-D and of one length, got {flag.shape} and {t.shape}"
        )
    if t.size and (np.any(np.diff(t) <= 0) or end_s < t[-1]):
        raise ValueError("t must increase strictly and end_s must not come before the last sample")
    edges = np.diff(np.concatenate([[0], flag.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    times = np.append(t, end_s)
    return [(float(t[a]), float(times[b])) for a, b in zip(starts, stops, strict=True)]


def read_episode_sources(directory: str | Path) -> dict[int, str] | None:
    """Each episode's source (expert, rollout or hil) as the dataset records it: the `source`
    column of `DIRECTORY/episodes.csv` (`vf sim` writes one), keyed by its `episode` column
    (LeRobot's episode_index). None when there is no such table or it has no `source` column.
    A bad row raises AnnotationError naming the file, the line and the problem."""
    path = Path(directory) / EPISODE_SOURCES_CSV
    if not path.is_file():
        return None
    problems: list[Problem] = []
    sources: dict[int, str] = {}
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f, skipinitialspace=True)
        if not reader.fieldnames or "source" not in reader.fieldnames:
            return None
        if "episode" not in reader.fieldnames:
            raise AnnotationError([Problem(str(path), 1, None, "has no 'episode' column")])
        for row in reader:
            line = reader.line_num
            text, source = (row.get("episode") or "").strip(), (row.get("source") or "").strip()
            if not re.fullmatch(r"\d+", text):
                problems.append(Problem(str(path), line, None, f"episode {text!r} is not an index"))
                continue
            episode = int(text)
            if source.lower() not in SOURCES:
                problems.append(
                    Problem(str(path), line, episode,
                            f"source {source!r} is not one of {', '.join(SOURCES)}")
                )  # fmt: skip
            elif episode in sources:
                problems.append(Problem(str(path), line, episode, "listed twice"))
            else:
                sources[episode] = source.lower()
    if problems:
        raise AnnotationError(problems)
    return sources
