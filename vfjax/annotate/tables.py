"""One episode's rows of the annotation tables, read and replaced without touching the others.

The tables are the ones of docs/annotations.md (`vfjax.formats.annotations`). An edit from the
page replaces the rows of one episode in failures.csv, intervals.csv and severity.csv and keeps
every other line of the files byte for byte (other episodes' rows, `unknown` template rows, the
`duration_s` column, blank lines): only the header line may grow by the columns the edit needs.
Whether the result is valid is decided by the project's validator
(`vfjax.formats.annotations.check_tables`, the one `vf annotations check` runs) before anything
is written. The files that changed are written as a set through a journal (`write_tables`): a
server killed at any moment leaves the three tables all old or, once `recover` has run (every
load does), all new. Writers hold an flock on `.vf-annotate.lock` in the annotations directory
from the version check to the last rename (`locked`).
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import json
import math
import os
import re
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vfjax.formats.annotations import (
    FAILURES_COLUMNS,
    FAILURES_CSV,
    INTERVALS_CSV,
    OUTCOMES,
    SEVERITY_COLUMNS,
    SEVERITY_CSV,
    TEMPLATE_COLUMNS,
    UNKNOWN,
)

NAMES = (FAILURES_CSV, INTERVALS_CSV, SEVERITY_CSV)
# The header a table gets when the first edit creates it (intervals.csv as `vf annotations init`
# writes it, with the episode's duration, which catches a table of another dataset).
NEW_HEADERS = {
    FAILURES_CSV: list(FAILURES_COLUMNS),
    INTERVALS_CSV: list(TEMPLATE_COLUMNS),
    SEVERITY_CSV: list(SEVERITY_COLUMNS),
}
_LINES = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+$")
_PAIR = re.compile(r"(start|end)_([1-9]\d*)")
LOCK_FILE = ".vf-annotate.lock"
JOURNAL_FILE = ".vf-annotate.journal.json"
_TMP_SUFFIX = ".vf-annotate.tmp"


class EditError(ValueError):
    """An edit that is not even a well-formed episode state (the page sent something odd)."""


@dataclass
class Record:
    episode: int | None  # None: the episode cell is not an integer
    start: int  # physical lines [start, end) of the file
    end: int
    cells: dict[str, str]


@dataclass
class Table:
    """One CSV file as its physical lines, its header and its records."""

    name: str
    data: bytes | None  # None: the file does not exist
    lines: list[str] = field(default_factory=list)
    bom: bool = False
    header: list[str] | None = None  # lower-cased, stripped column names
    header_line: int | None = None
    records: list[Record] = field(default_factory=list)
    readable: bool = True  # false: not UTF-8 or not CSV (the validator names the problem)

    @classmethod
    def parse(cls, name: str, data: bytes | None) -> Table:
        table = cls(name, data)
        if data is None:
            return table
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            table.readable = False
            return table
        table.bom = text.startswith("\ufeff")
        table.lines = _LINES.findall(text.removeprefix("\ufeff"))
        reader = csv.reader(iter(table.lines), skipinitialspace=True)
        done = 0
        try:
            for raw in reader:
                start, done = done, reader.line_num
                cells = [c.strip() for c in raw]
                if not any(cells):
                    continue
                if table.header is None:
                    table.header = [c.lower() for c in cells]
                    table.header_line = start
                    continue
                row = dict(zip(table.header, cells, strict=False))
                try:
                    episode = int(row.get("episode", ""))
                except ValueError:
                    episode = None
                table.records.append(Record(episode, start, done, row))
        except csv.Error:
            table.readable = False
        return table

    def rows_of(self, episode: int) -> list[Record]:
        return [r for r in self.records if r.episode == episode]

    @property
    def eol(self) -> str:
        for line in self.lines:
            for end in ("\r\n", "\n", "\r"):
                if line.endswith(end):
                    return end
        return "\n"

    def replaced(self, episode: int, rows: list[dict[str, str]], extra_columns: list[str]) -> bytes:
        """The file with `episode`'s records replaced by `rows` (cells by column name), its
        header extended by `extra_columns`."""
        eol = self.eol
        header = list(self.header) if self.header is not None else list(NEW_HEADERS[self.name])
        lines = list(self.lines)
        added = [c for c in extra_columns if c not in header]
        if self.header is None:
            lines = [*lines, _csv_line(header, eol)]
            header_at = len(lines) - 1
        else:
            header_at = self.header_line
            if added:
                old = lines[header_at]
                body = old.rstrip("\r\n")
                lines[header_at] = body + "," + _csv_line(added, "").strip() + old[len(body) :]
            header = header + added
        if lines and not re.search(r"[\r\n]$", lines[-1]):
            lines[-1] += eol
        new = [_csv_line([row.get(c, "") for c in header], eol) for row in rows]
        old_rows = self.rows_of(episode) if self.header is not None else []
        if old_rows:
            at = old_rows[0].start
        else:
            later = [r for r in self.records if r.episode is not None and r.episode > episode]
            at = later[0].start if later and self.header is not None else len(lines)
            at = max(at, header_at + 1)
        dropped = {i for r in old_rows for i in range(r.start, r.end)}
        out = [line for i, line in enumerate(lines[:at]) if i not in dropped]
        out += new
        out += [line for i, line in enumerate(lines[at:], at) if i not in dropped]
        text = "".join(out)
        return (("\ufeff" if self.bom else "") + text).encode("utf-8")


def _csv_line(cells: list[str], eol: str) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator=eol).writerow(cells)
    return buf.getvalue()


def read_tables(directory: Path) -> dict[str, bytes | None]:
    """The bytes of the three tables in `directory` (None for a missing one)."""
    out: dict[str, bytes | None] = {}
    for name in NAMES:
        path = directory / name
        out[name] = path.read_bytes() if path.is_file() else None
    return out


def version(tables: dict[str, bytes | None]) -> str:
    """A digest of the three tables' bytes: what the page must have loaded for an edit to apply."""
    digest = hashlib.sha256()
    for name in NAMES:
        data = tables.get(name)
        digest.update(name.encode() + (b"\0missing\0" if data is None else b"\0" + data + b"\0"))
    return digest.hexdigest()[:16]


def _value(cell: str) -> float | str | None:
    """A time or severity cell as the page shows it: a number, the text when it is none, or
    None when blank."""
    if not cell:
        return None
    try:
        x = float(cell)
    except ValueError:
        return cell
    return x if math.isfinite(x) else cell


def episode_state(tables: dict[str, Table], episode: int) -> dict[str, Any]:
    """What the tables say about one episode, as the page edits it: outcome (success, failure,
    unknown, or the text written), t_fail, reason, stages_done, intervals with severity."""
    failure = next(iter(tables[FAILURES_CSV].rows_of(episode)), None)
    outcome_row = next(iter(tables[INTERVALS_CSV].rows_of(episode)), None)
    severity: dict[int, float | str | None] = {}
    for r in tables[SEVERITY_CSV].rows_of(episode):
        try:
            severity.setdefault(int(r.cells.get("interval", "")), _value(r.cells.get("severity")))
        except ValueError:
            pass
    if outcome_row is not None:
        word = outcome_row.cells.get("outcome", "")
        outcome = word.lower() if word.lower() in (*OUTCOMES, UNKNOWN) else word
    else:
        outcome = "failure" if failure is not None else UNKNOWN
    intervals = []
    if outcome_row is not None:
        numbers = sorted(
            {int(m[2]) for c in outcome_row.cells if (m := _PAIR.fullmatch(c))} & set(range(1, 100))
        )
        for j in numbers:
            start = outcome_row.cells.get(f"start_{j}", "")
            end = outcome_row.cells.get(f"end_{j}", "")
            if start or end:
                intervals.append(
                    {"start": _value(start), "end": _value(end), "severity": severity.get(j, 0.0)}
                )
    rows = [r for r in (failure, outcome_row) if r is not None]
    reasons = [r.cells.get("reason", "") for r in rows if r.cells.get("reason", "")]
    stages = [r.cells.get("stages_done", "") for r in rows if r.cells.get("stages_done", "")]
    return {
        "outcome": outcome,
        "t_fail": _value(failure.cells.get("t_fail", "")) if failure is not None else None,
        "reason": reasons[0] if reasons else "",
        "stages_done": stages[0] if stages else "",
        "intervals": intervals,
        "has_rows": bool(rows),
    }


def floor_time(x: float) -> float:
    """A time in seconds as the largest number of at most 6 decimals not above it, nor above it
    as a float32 (a LeRobot timestamp): a mark on frame k (k / fps) then never lands after that
    frame's timestamp, so `t < t_fail` and `start <= t` hold for the frame marked."""
    try:
        as_f32 = struct.unpack("f", struct.pack("f", x))[0]
    except OverflowError:
        as_f32 = x
    t = min(x, as_f32)
    c = round(t, 6)
    while c > t:
        c = round(c - 1e-6, 6)
    return c + 0.0  # no -0.0


def frame_time(x: float, fps: float | None) -> float:
    """A time as written to the tables: one within 2 microseconds of a frame's time k / fps is
    that frame's, floored (`floor_time`; so writing a time read back from the tables gives the
    same text again); any other is rounded to the microsecond."""
    if fps:
        k = round(x * fps)
        if abs(x - k / fps) < 2e-6:
            return floor_time(k / fps)
        return round(x, 6) + 0.0
    return floor_time(x)


def _cell(value: Any, what: str, *, time: bool = False, fps: float | None = None) -> str:
    """A number as the shortest text that reads back as it (a time on a frame floored to the
    microsecond, `frame_time`), a string as written; None as blank."""
    if value is None:
        return ""
    if isinstance(value, bool):
        raise EditError(f"{what} is {value!r}, not a number")
    if isinstance(value, int | float):
        if not math.isfinite(value):
            raise EditError(f"{what} is not a finite number")
        return repr(frame_time(float(value), fps) if time else round(float(value), 6))
    if isinstance(value, str):
        return value.strip()
    raise EditError(f"{what} is {type(value).__name__}, not a number or text")


def edited_tables(
    tables: dict[str, Table],
    episode: int,
    state: dict[str, Any],
    duration_s: float,
    fps: float | None = None,
) -> dict[str, bytes]:
    """The bytes of the tables with `episode`'s rows replaced by what `state` says (the files
    whose bytes change; the validator judges the result). Times on a frame of `fps` are
    written floored (`frame_time`)."""
    if not isinstance(state, dict):
        raise EditError("the annotation is not a JSON object")
    outcome = state.get("outcome", UNKNOWN)
    if not isinstance(outcome, str):
        raise EditError(f"outcome is {outcome!r}, not text")
    outcome = outcome.strip()
    reason = state.get("reason") or ""
    if not isinstance(reason, str):
        raise EditError("reason is not text")
    reason = " ".join(reason.split())  # one line: a newline would split the CSV row
    stages_done = _cell(state.get("stages_done"), "stages_done")
    t_fail = _cell(state.get("t_fail"), "t_fail", time=True, fps=fps)
    intervals = state.get("intervals") or []
    if not isinstance(intervals, list) or not all(isinstance(i, dict) for i in intervals):
        raise EditError("intervals is not a list of {start, end, severity} objects")
    if outcome.lower() == UNKNOWN and t_fail:
        raise EditError(
            "t_fail is marked but the outcome is unknown: mark the episode a failure (x) or "
            "clear t_fail"
        )
    pairs = [
        (
            _cell(i.get("start"), "start", time=True, fps=fps),
            _cell(i.get("end"), "end", time=True, fps=fps),
        )
        for i in intervals
    ]
    severities = [_cell(i.get("severity"), "severity") for i in intervals]

    old_outcome = next(iter(tables[INTERVALS_CSV].rows_of(episode)), None)
    header = tables[INTERVALS_CSV].header or NEW_HEADERS[INTERVALS_CSV]
    pair_columns = [f"{e}_{j}" for j in range(1, len(pairs) + 1) for e in ("start", "end")]
    outcome_cells = {"episode": str(episode), "outcome": outcome, "reason": reason}
    outcome_cells["stages_done"] = stages_done
    if "duration_s" in header:
        kept = old_outcome.cells.get("duration_s", "") if old_outcome is not None else ""
        outcome_cells["duration_s"] = kept or repr(round(duration_s, 3))
    for j, (start, end) in enumerate(pairs, 1):
        outcome_cells[f"start_{j}"], outcome_cells[f"end_{j}"] = start, end
    write_outcome = (
        outcome.lower() != UNKNOWN or old_outcome is not None or pairs or stages_done or reason
    )  # a reason noted before the outcome is known is kept too
    outcome_rows = [outcome_cells] if write_outcome else []
    # the columns the row fills in: a header without them grows by them, nothing more
    need = ["outcome", *pair_columns, *(c for c in ("stages_done", "reason") if outcome_cells[c])]

    failure_rows = []
    if outcome.lower() == "failure" or t_fail:
        failure_rows = [
            {
                "episode": str(episode),
                "t_fail": t_fail,
                "stages_done": stages_done,
                "reason": reason,
            }
        ]
    severity_rows = [
        {"episode": str(episode), "interval": str(j), "severity": s}
        for j, s in enumerate(severities, 1)
        if s and _value(s) != 0.0
    ]
    rows = {INTERVALS_CSV: outcome_rows, FAILURES_CSV: failure_rows, SEVERITY_CSV: severity_rows}
    filled = [c for c in FAILURES_COLUMNS if failure_rows and failure_rows[0][c]]
    columns = {INTERVALS_CSV: need, FAILURES_CSV: filled, SEVERITY_CSV: []}
    out = {}
    for name in NAMES:
        table = tables[name]
        if table.data is None and not rows[name]:
            continue  # a table that does not exist is created only when it gets a row
        data = table.replaced(episode, rows[name], columns[name] if rows[name] else [])
        if data != table.data:
            out[name] = data
    return out


@contextlib.contextmanager
def locked(directory: Path) -> Iterator[None]:
    """An exclusive flock on DIRECTORY/.vf-annotate.lock (created with the directory): every
    `vf annotate` server holds it from reading the tables for the version check to the last
    rename, so two servers on the same tables never interleave."""
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_temp(directory: Path, name: str, data: bytes) -> Path:
    """`data` in a new uniquely named file beside `name`, fsynced."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=_TMP_SUFFIX, dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def _rename(src: Path, dst: Path) -> None:  # one place for the tests to inject a failure
    os.replace(src, dst)


def write_tables(directory: Path, files: dict[str, bytes]) -> None:
    """Write the changed tables as a set. Each goes to a uniquely named temporary file beside it
    (fsynced); then the journal, DIRECTORY/.vf-annotate.journal.json, naming every (temporary,
    table) pair, appears by an atomic rename (fsynced); then the temporaries are renamed over
    the tables and the journal removed. A kill before the journal appears leaves the old tables
    (and temporaries that `recover` removes); a kill after it leaves a set that `recover`
    finishes. The caller holds `locked(directory)`."""
    directory.mkdir(parents=True, exist_ok=True)
    written: list[tuple[Path, Path]] = []
    journal = directory / JOURNAL_FILE
    committed = False
    try:
        for name, data in files.items():
            if name not in NAMES:
                raise ValueError(f"{name} is not an annotation table")
            written.append((_write_temp(directory, name, data), directory / name))
        manifest = json.dumps({"rename": [[src.name, dst.name] for src, dst in written]})
        staged = _write_temp(directory, JOURNAL_FILE, manifest.encode())
        os.replace(staged, journal)
        _fsync_dir(directory)
        committed = True
        for src, dst in written:
            _rename(src, dst)
        _fsync_dir(directory)
        journal.unlink()
        _fsync_dir(directory)
    except BaseException:
        if not committed:
            for src, _ in written:
                src.unlink(missing_ok=True)
        raise


def recover(directory: Path) -> bool:
    """Finish a set of tables a killed writer left half renamed (the journal of `write_tables`),
    and remove temporaries of a set that never got its journal. Returns whether a set was
    finished. The caller holds `locked(directory)`."""
    journal = directory / JOURNAL_FILE
    finished = False
    if journal.is_file():
        try:
            pairs = json.loads(journal.read_text())["rename"]
        except (OSError, ValueError, KeyError, TypeError):
            pairs = []  # cannot happen (the journal appears whole by a rename): drop it
        for src, dst in pairs:
            if dst in NAMES and "/" not in src and (directory / src).is_file():
                os.replace(directory / src, directory / dst)
                finished = True
        _fsync_dir(directory)
        journal.unlink()
        _fsync_dir(directory)
    for stray in directory.glob(f".*{_TMP_SUFFIX}"):
        stray.unlink(missing_ok=True)
    return finished


def needs_recovery(directory: Path) -> bool:
    return (directory / JOURNAL_FILE).exists() or any(directory.glob(f".*{_TMP_SUFFIX}"))
