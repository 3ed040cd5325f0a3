"""Task stage vocabularies and the keyword matcher from a free-text failure reason to s_fail.

``stages_done`` (the paper's s_fail) counts the fully completed stages. A reason that names one
stage says that stage is where the episode went wrong, so every stage before it was done: on the
sandwich task "couldn't pick lettuce" names stage index 4 and gives stages_done = 4 (bottom bun,
patty, cheese and tomato were done). Phrases that name no stage, or whose failed stage is not the
one they name ("dropped the peg"), are handled by per-task phrase rules, which are tried first.
"""

from __future__ import annotations

import difflib
import json
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

from vfjax.formats.errors import VfError


class TaskError(VfError):
    """A task (stage vocabulary and rules) that is not valid; the message names the file."""


class StageMatchError(VfError):
    """A reason that names no stage (and matches no rule), or names several different stages."""


@dataclass(frozen=True)
class PhraseRule:
    pattern: str  # regex, searched case-insensitively in the normalised reason
    stages_done: int  # what a reason matching the pattern means


def normalise_reason(reason: str) -> str:
    """Lowercase, curly apostrophes to ', whitespace runs to one space (what rules see)."""
    text = reason.lower().replace("\u2019", "'").replace("\u2018", "'")
    return " ".join(text.split())


def _term_regex(term: str) -> str:
    # Whole words only ("cheese" must not fire inside "cheeseburger"); spaces, hyphens and
    # underscores are interchangeable so "hand over", "hand-over" and "hand_over" are one term.
    words = re.split(r"[\s_-]+", normalise_reason(term).strip(" _-"))
    return r"(?<!\w)" + r"[\s_-]+".join(map(re.escape, words)) + r"(?!\w)"


@dataclass(frozen=True)
class TaskStages:
    name: str
    stages: tuple[str, ...]  # ordered stage names; index i failed => stages_done = i
    # Extra synonyms per stage; the stage name itself, with "_" read as a space, always counts.
    keywords: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    rules: tuple[PhraseRule, ...] = ()  # tried first, in order; the first match wins

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise TaskError(f"task name must be a non-empty string, not {self.name!r}")
        where = f"task {self.name!r}"
        if isinstance(self.stages, str) or not self.stages:
            raise TaskError(f"{where}: stages must be a non-empty list of stage names")
        if not isinstance(self.keywords, Mapping):
            raise TaskError(f"{where}: keywords must map stage names to lists of synonyms")
        if any(isinstance(terms, str) for terms in self.keywords.values()):
            raise TaskError(f"{where}: each stage's keywords must be a list of strings")
        # Freeze what callers (or TOML) pass as lists, so a registered task cannot change later.
        object.__setattr__(self, "stages", tuple(self.stages))
        object.__setattr__(self, "rules", tuple(self.rules))
        frozen = {stage: tuple(terms) for stage, terms in self.keywords.items()}
        object.__setattr__(self, "keywords", MappingProxyType(frozen))

        if any(not isinstance(s, str) or not s.strip() for s in self.stages):
            raise TaskError(f"{where}: stage names must be non-empty strings: {self.stages}")
        if dupes := sorted({s for s in self.stages if self.stages.count(s) > 1}):
            raise TaskError(f"{where}: stage names must be unique; repeated: {', '.join(dupes)}")
        if unknown := sorted(set(self.keywords) - set(self.stages)):
            raise TaskError(
                f"{where}: keywords for unknown stage(s) {', '.join(unknown)} "
                f"(stages: {', '.join(self.stages)})"
            )
        owner: dict[str, str] = {}
        for stage in self.stages:
            for term in self._terms(stage):
                if not isinstance(term, str) or not term.strip(" _-"):
                    raise TaskError(f"{where}: keywords of {stage!r} must be non-empty strings")
                key = _term_regex(term)
                if owner.setdefault(key, stage) != stage:
                    # A term shared by two stages would make every reason using it ambiguous.
                    raise TaskError(
                        f"{where}: keyword {term!r} belongs to both {owner[key]!r} and {stage!r}"
                    )
        for i, rule in enumerate(self.rules, 1):
            if not isinstance(rule, PhraseRule):
                raise TaskError(f"{where}: rule {i} must be a PhraseRule, not {rule!r}")
            count = rule.stages_done
            if isinstance(count, bool) or not isinstance(count, int):
                raise TaskError(f"{where}: rule {i} stages_done must be an integer, not {count!r}")
            if not 0 <= count <= self.n_stages:
                raise TaskError(
                    f"{where}: rule {i} stages_done {count} is outside 0 to {self.n_stages}"
                )
            if not isinstance(rule.pattern, str) or not rule.pattern:
                raise TaskError(f"{where}: rule {i} pattern must be a non-empty regex string")
            try:
                re.compile(rule.pattern, re.IGNORECASE)
            except re.error as e:
                raise TaskError(f"{where}: rule {i} pattern {rule.pattern!r}: {e}") from e

    def to_dict(self) -> dict:
        """The task as plain JSON values (what a run keeps in assets.json); `task_from_dict`
        reads it back."""
        return {
            "name": self.name,
            "stages": list(self.stages),
            "keywords": {stage: list(terms) for stage, terms in self.keywords.items()},
            "rules": [{"pattern": r.pattern, "stages_done": r.stages_done} for r in self.rules],
        }

    def to_toml(self) -> str:
        """The task as a TOML file `load_task` reads back (the format of docs/annotations.md)."""

        def q(text: str) -> str:
            return json.dumps(text)  # a JSON string is a TOML basic string

        lines = [f"name = {q(self.name)}", f"stages = [{', '.join(map(q, self.stages))}]"]
        if self.keywords:
            lines += ["", "[keywords]"]
            lines += [f"{q(k)} = [{', '.join(map(q, v))}]" for k, v in self.keywords.items()]
        for rule in self.rules:
            lines += ["", "[[rules]]", f"pattern = {q(rule.pattern)}"]
            lines += [f"stages_done = {rule.stages_done}"]
        return "\n".join(lines) + "\n"

    def __hash__(self):
        return hash((self.name, self.stages, tuple(self.keywords.items()), self.rules))

    @property
    def n_stages(self) -> int:
        return len(self.stages)

    def _terms(self, stage: str) -> tuple[str, ...]:
        return (stage, *self.keywords.get(stage, ()))

    @cached_property
    def _stage_patterns(self) -> tuple[re.Pattern[str], ...]:
        return tuple(
            re.compile("|".join(map(_term_regex, self._terms(stage)))) for stage in self.stages
        )

    def match(self, reason: str) -> int:
        """stages_done for a free-text reason; StageMatchError when it names no stage or several."""
        text = normalise_reason(reason)
        for rule in self.rules:
            if re.search(rule.pattern, text, re.IGNORECASE):
                return rule.stages_done
        named = [i for i, pattern in enumerate(self._stage_patterns) if pattern.search(text)]
        if len(named) == 1:
            return named[0]
        if not named:
            raise StageMatchError(
                f"reason {reason!r} names no stage of task {self.name!r} and matches none of "
                f"its phrase rules (stages: {', '.join(self.stages)})"
            )
        raise StageMatchError(
            f"reason {reason!r} names several stages of task {self.name!r} "
            f"({', '.join(self.stages[i] for i in named)}), so which one failed is ambiguous"
        )


# The six-stage sandwich of the paper. "bun" alone would name both buns, so it is not a keyword.
SANDWICH = TaskStages(
    name="sandwich",
    stages=("bottom_bun", "patty", "cheese", "tomato", "lettuce", "top_bun"),
    keywords={
        "bottom_bun": ("bottom buns", "lower bun"),
        "patty": ("patties",),
        "cheese": ("cheeses",),
        "tomato": ("tomatoes",),
        "top_bun": ("top buns", "upper bun"),
    },
)

# Words for a dropped object; used by both ALOHA tasks.
_DROP = r"\b(drop\w*|slip\w*|fell|falls?|falling|lost)\b"

# gym-aloha TransferCubeTask rewards: 1 right gripper touches the cube, 2 it lifts it off the table,
# 3 the left gripper touches it (handover attempted), 4 the left gripper holds it off the table.
TRANSFER_CUBE = TaskStages(
    name="transfer-cube",
    stages=("touch", "lift", "handover", "transfer"),
    keywords={
        "touch": ("touched", "reach", "reached", "grasp", "grasped", "grab", "grip", "pick up"),
        "lift": ("lifting", "lifted", "raise"),
        "handover": ("hand over", "handoff", "hand off", "pass"),
        "transfer": ("transferring", "transferred"),
    },
    rules=(
        # The left arm only acts in the handover, so the right arm had touched and lifted the cube.
        PhraseRule(r"\bleft (arm|gripper|hand|fingers?)\b", 2),
        # A dropped cube was in the air in the right gripper: touch and lift were done.
        PhraseRule(_DROP, 2),
        # The right gripper closing on nothing: not even the touch happened.
        PhraseRule(r"\bmiss\w*\b.*\bcube\b|\bgripper\b.*\bmiss", 0),
    ),
)

# gym-aloha InsertionTask rewards: 1 both grippers touch their objects (left the socket, right the
# peg), 2 both are lifted off the table, 3 the peg touches the socket in the air, 4 the peg touches
# the pin inside the socket (inserted).
INSERTION = TaskStages(
    name="insertion",
    stages=("grasp", "lift", "align", "insert"),
    keywords={
        "grasp": ("grasped", "grasping", "grab", "grip", "pick up"),
        "lift": ("lifting", "lifted", "raise"),
        "align": ("alignment", "aligned", "misaligned", "misalignment", "line up"),
        "insert": ("insertion", "inserting", "inserted"),
    },
    rules=(
        # The peg reached the socket but not its hole or pin: aligned, the insertion failed.
        PhraseRule(r"\bmiss\w*\b.*\b(hole|pin)\b", 3),
        # The peg, carried in the air, never touched the socket: the alignment failed.
        PhraseRule(r"\bpeg\b.*\bmiss\w*\b.*\bsocket\b", 2),
        # A dropped peg or socket had been grasped and lifted.
        PhraseRule(_DROP, 2),
        # A gripper that misses the peg or socket: the grasp failed.
        PhraseRule(r"\bmiss\w*\b.*\b(peg|socket)\b|\bgripper\b.*\bmiss", 0),
    ),
)

TASKS: dict[str, TaskStages] = {task.name: task for task in (SANDWICH, TRANSFER_CUBE, INSERTION)}


def get_task(name: str) -> TaskStages:
    """A registered task by name; an unknown name raises ValueError with a "did you mean"."""
    if name in TASKS:
        return TASKS[name]
    close = difflib.get_close_matches(name, TASKS, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise TaskError(
        f"unknown task {name!r}{hint} (known tasks: {', '.join(sorted(TASKS))}; "
        "a task of your own can be loaded from a TOML file)"
    )


def task_from_dict(data: Mapping, where: str = "task") -> TaskStages:
    """A task from `TaskStages.to_dict`'s form (a run's assets.json); TaskError names `where`."""
    try:
        return TaskStages(
            name=data["name"],
            stages=tuple(data["stages"]),
            keywords=dict(data.get("keywords") or {}),
            rules=tuple(PhraseRule(**rule) for rule in data.get("rules") or ()),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise TaskError(f"{where}: not a task ({e})") from e


def load_task(path: str | Path) -> TaskStages:
    """A task from a TOML file: name, stages, optional [keywords] and [[rules]].

    The format is in docs/annotations.md; a missing or bad file raises TaskError naming it.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise TaskError(f"{path}: no such task file (vf task init writes one)") from None
    except IsADirectoryError:
        raise TaskError(f"{path}: is a directory, not a task file") from None
    except tomllib.TOMLDecodeError as e:
        raise TaskError(f"{path}: not valid TOML: {e}") from e
    if unknown := sorted(set(data) - {"name", "stages", "keywords", "rules"}):
        raise TaskError(
            f"{path}: unknown key(s) {', '.join(unknown)} (known: name, stages, keywords, rules)"
        )
    if missing := [key for key in ("name", "stages") if key not in data]:
        raise TaskError(f"{path}: missing key(s) {', '.join(missing)}")
    rules = data.get("rules", [])
    if not isinstance(rules, list):
        raise TaskError(f"{path}: rules must be an array of tables ([[rules]])")
    for i, rule in enumerate(rules, 1):
        if not isinstance(rule, dict) or set(rule) != {"pattern", "stages_done"}:
            raise TaskError(f"{path}: rule {i} must have exactly the keys pattern and stages_done")
    if not isinstance(data["stages"], list):
        raise TaskError(f"{path}: stages must be a list of stage names")
    try:
        return TaskStages(
            name=data["name"],
            stages=tuple(data["stages"]),
            keywords=data.get("keywords", {}),
            rules=tuple(PhraseRule(**rule) for rule in rules),
        )
    except ValueError as e:
        raise TaskError(f"{path}: {e}") from e
