"""Kill anywhere, lose nothing: the real `vf` processes SIGKILLed at seeded random points and
rerun, each result compared with the uninterrupted run's (experiments/kill_anywhere.py).

The short form (`make test`) kills the cheap commands once or twice each on one tiny input: a
toy feature store (tests/toy.py) that `vf train` trains, the run `vf export` exports, and a tiny
LeRobot dataset with a critic's predictions (tests/test_weights.py) that `vf weights` weighs.
`vf extract` killed and resumed is tests/test_extract_cli.py's. The long form (`make test-long`)
runs the driver on every command with many trials.
"""

import pytest
from toy import toy_corpus, toy_store

from experiments import kill_anywhere as K


def _failures(report: dict) -> list[dict]:
    return [t for c in report["commands"].values() for t in c["trials"] if "failure" in t]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny
    from toy import CRITIC_LENGTHS as LENGTHS
    from toy import write_predictions as _write_predictions

    from vfjax.formats.annotations import EpisodeInfo, write_annotations
    from vfjax.formats.stages import get_task

    work = tmp_path_factory.mktemp("kill")
    corpus, anns = toy_corpus(n_episodes=12)
    toy_store(work / "store", corpus)
    infos = {
        e.episode: EpisodeInfo(e.episode, e.duration_s, None, e.source) for e in corpus.episodes
    }
    write_annotations(work / "annotations", anns, infos, get_task("sandwich"))
    dataset = tiny.write_v30(work / "ds", lengths=LENGTHS, cameras=("cam_high",), size=(16, 16))
    scored = work / "scored"
    _write_predictions(scored / "eval" / "predictions.parquet", LENGTHS, tiny.takeover)
    settings = ("--config", "tiny", "--set", "train.max_epochs=2", "--set", "data.task=sandwich")
    return K.Inputs(
        work, store=work / "store", annotations=work / "annotations", train_settings=settings,
        scored_run=scored, dataset=dataset,
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.serial  # its kill points are fractions of a reference run's wall time
def test_killed_train_weights_and_export_rerun_to_the_uninterrupted_result(inputs):
    """One kill of `vf train` (then --resume) and of `vf weights`, two of `vf export` (one into a
    fresh output, one with --force over a complete one, which must survive the kill whole)."""
    report = {"commands": {}}
    for name, trials in (("train", 1), ("weights", 1), ("export", 2)):
        got = K.run([name], trials, 0, inputs.work, inputs=inputs, log=lambda s: None)
        report["commands"] |= got["commands"]
    assert not _failures(report), _failures(report)
    for name, trials in (("train", 1), ("weights", 1), ("export", 2)):
        summary = report["commands"][name]["summary"]
        assert summary["trials"] == summary["rerun_equal"] == trials, summary
    assert report["commands"]["train"]["trials"][0]["work"]["redone"] == 0


@pytest.mark.long
@pytest.mark.parametrize("after_output", [False, True], ids=["from-start", "after-output"])
def test_every_command_killed_many_times(tmp_path_factory, after_output):
    """Six kills of each command, over its whole run or over the part after its first output
    (the two share their references)."""
    work = tmp_path_factory.getbasetemp() / "kill-long"
    report = K.run(list(K.COMMANDS), 6, 1, work, after_output=after_output, log=print)
    assert not _failures(report), _failures(report)
    for c in report["commands"].values():
        assert c["summary"]["rerun_equal"] == c["summary"]["trials"], c["summary"]
