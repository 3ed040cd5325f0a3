"""The stage vocabularies and the reason -> stages_done matcher."""

import pytest

from vfjax.formats.stages import (
    TASKS,
    PhraseRule,
    StageMatchError,
    TaskStages,
    get_task,
    load_task,
)

SANDWICH = get_task("sandwich")


@pytest.mark.parametrize(
    ("reason", "stages_done"),
    [
        # The paper's three examples.
        ("couldn't pick lettuce", 4),
        ("two patties", 1),
        ("scratching cheese", 2),
        # Case, curly apostrophes, extra whitespace, underscores and hyphens.
        ("Couldn\u2019t  pick\tLETTUCE", 4),
        ("placed the bottom bun crooked", 0),
        ("top_bun missing", 5),
        ("top-bun slid off", 5),
        ("the tomatoes rolled away", 3),
        # The same stage named twice is still one stage.
        ("cheese torn, cheese dropped", 2),
    ],
)
def test_sandwich_reasons(reason, stages_done):
    assert SANDWICH.match(reason) == stages_done


def test_sandwich_stages_follow_the_paper():
    assert SANDWICH.stages == ("bottom_bun", "patty", "cheese", "tomato", "lettuce", "top_bun")
    assert SANDWICH.n_stages == 6


@pytest.mark.parametrize("reason", ["bun fell", "stuck", "", "cheeseburger everywhere"])
def test_a_reason_that_names_no_stage_is_an_error_quoting_it(reason):
    with pytest.raises(StageMatchError, match="names no stage") as e:
        SANDWICH.match(reason)
    assert repr(reason) in str(e.value)
    assert isinstance(e.value, ValueError)


def test_a_reason_that_names_several_stages_is_ambiguous():
    with pytest.raises(StageMatchError, match=r"several stages .*\(patty, cheese\)") as e:
        SANDWICH.match("patty landed on the cheese")
    assert "'patty landed on the cheese'" in str(e.value)


def test_rules_come_first_and_the_first_match_wins():
    task = TaskStages(
        name="t",
        stages=("a", "b", "c"),
        rules=(PhraseRule(r"\bslip", 2), PhraseRule(r"slip|b", 0)),
    )
    assert task.match("a slipped") == 2  # rule 1, although stage "a" is named
    assert task.match("B went wrong") == 0  # rule 2 (case-insensitive), although "b" is named
    assert task.match("c") == 2


@pytest.mark.parametrize(
    ("task", "reason", "stages_done"),
    [
        ("transfer-cube", "dropped cube during handover", 2),
        ("transfer-cube", "cube slipped out of the right gripper", 2),
        ("transfer-cube", "missed the cube", 0),
        ("transfer-cube", "stuck: gripper keeps missing", 0),
        ("transfer-cube", "left gripper missed the cube", 2),
        ("transfer-cube", "never grasped", 0),
        ("transfer-cube", "could not lift it", 1),
        ("transfer-cube", "hand-over failed", 2),
        ("transfer-cube", "cube not transferred", 3),
        ("insertion", "dropped the peg", 2),
        ("insertion", "peg missed the socket", 2),
        ("insertion", "stuck: gripper keeps missing", 0),
        ("insertion", "gripper missed the socket", 0),
        ("insertion", "peg missed the hole", 3),
        ("insertion", "could not lift the socket", 1),
        ("insertion", "misaligned", 2),
        ("insertion", "insertion failed", 3),
    ],
)
def test_aloha_reasons(task, reason, stages_done):
    assert get_task(task).match(reason) == stages_done


def test_aloha_tasks_have_four_stages_like_their_rewards():
    assert get_task("transfer-cube").stages == ("touch", "lift", "handover", "transfer")
    assert get_task("insertion").stages == ("grasp", "lift", "align", "insert")


def test_registry():
    assert set(TASKS) == {"sandwich", "transfer-cube", "insertion"}
    assert all(get_task(name) is task for name, task in TASKS.items())
    with pytest.raises(ValueError, match=r"did you mean 'sandwich'\?.*insertion, sandwich"):
        get_task("sandwhich")
    with pytest.raises(ValueError, match="known tasks: insertion, sandwich, transfer-cube"):
        get_task("zzz")


def test_tasks_are_frozen_and_hashable():
    task = TaskStages(name="t", stages=["a", "b"], keywords={"a": ["alpha"]}, rules=[])
    assert task.stages == ("a", "b")
    assert task.keywords["a"] == ("alpha",)
    with pytest.raises(TypeError):
        task.keywords["b"] = ("beta",)
    assert hash(task) == hash(TaskStages(name="t", stages=("a", "b"), keywords={"a": ("alpha",)}))
    assert task.match("ALPHA") == 0


@pytest.mark.parametrize(
    ("kwargs", "phrase"),
    [
        ({"stages": ()}, "non-empty list"),
        ({"stages": ("a", "a")}, "repeated: a"),
        ({"stages": ("a", "")}, "non-empty strings"),
        ({"name": ""}, "task name"),
        ({"keywords": {"z": ("zed",)}}, "unknown stage"),
        ({"keywords": {"a": "alpha"}}, "list of strings"),
        ({"keywords": {"b": ("a",)}}, "belongs to both 'a' and 'b'"),
        ({"keywords": {"a": ("",)}}, "non-empty strings"),
        ({"rules": (PhraseRule("x", 3),)}, "outside 0 to 2"),
        ({"rules": (PhraseRule("x", -1),)}, "outside 0 to 2"),
        ({"rules": (PhraseRule("(", 1),)}, "rule 1 pattern"),
        ({"rules": (PhraseRule("x", True),)}, "must be an integer"),
        ({"rules": (("x", 1),)}, "must be a PhraseRule"),
    ],
)
def test_task_validation(kwargs, phrase):
    with pytest.raises(ValueError, match=phrase):
        TaskStages(**{"name": "t", "stages": ("a", "b"), **kwargs})


TOML_TASK = r"""
name = "pick-bottle"
stages = ["reach", "grasp", "lift_bottle"]

[keywords]
grasp = ["grab", "grip"]

[[rules]]
pattern = '\bknocked\b'
stages_done = 0

[[rules]]
pattern = "slipped out"
stages_done = 2
"""


def test_load_task(tmp_path):
    path = tmp_path / "task.toml"
    path.write_text(TOML_TASK)
    task = load_task(path)
    assert task == TaskStages(
        name="pick-bottle",
        stages=("reach", "grasp", "lift_bottle"),
        keywords={"grasp": ("grab", "grip")},
        rules=(PhraseRule(r"\bknocked\b", 0), PhraseRule("slipped out", 2)),
    )
    assert task.match("could not grab it") == 1
    assert task.match("failed to lift bottle") == 2
    assert task.match("knocked the bottle over while grasping") == 0


@pytest.mark.parametrize(
    ("text", "phrase"),
    [
        ('name = "x"\nstages = ["a"]\nstage = 1\n', "unknown key"),
        ('name = "x"\n', "missing key.*stages"),
        ('name = "x"\nstages = "a"\n', "list of stage names"),
        ('name = "x"\nstages = ["a"]\n[[rules]]\npattern = "p"\n', "exactly the keys"),
        (
            'name = "x"\nstages = ["a"]\n[[rules]]\npattern = "p"\nstages_done = 5\n',
            "outside 0 to 1",
        ),
        ('name = "x"\nstages = ["a"]\n[keywords]\nb = ["c"]\n', "unknown stage"),
        ("name = \n", "not valid TOML"),
    ],
)
def test_load_task_errors_name_the_file(tmp_path, text, phrase):
    path = tmp_path / "task.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=phrase) as e:
        load_task(path)
    assert str(path) in str(e.value)
