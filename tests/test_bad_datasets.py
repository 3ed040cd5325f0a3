"""The corpus of corrupted LeRobot datasets (tests/bad_datasets.py) through `vf extract`.

Each bad dataset is refused with one line, `error: ...` and exit code 2, that names the dataset,
the episode where one applies, the file and the problem; an episode's problem is skipped and
listed under --skip-bad-episodes. A refused run, even with --force, leaves the complete store
already in --out as it was, byte for byte.
"""

import functools
import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import bad_datasets as bad  # noqa: E402
from toy import VIEWS_TOML  # noqa: E402  (its camera is bad.CAMERA)

from features.store_writer import REPLACED, REPLACING  # noqa: E402
from vfjax.cli import app  # noqa: E402
from vfjax.formats.store import open_store  # noqa: E402

FAST = ["--random-init", "--encoder-size", "vit-s16", "--resolution", "32", "--stride-s", "1"]
CASES = [pytest.param(b, id=b.name) for b in bad.CORPUS]


@dataclass(frozen=True)
class Corpus:
    roots: dict[str, Path]
    views: Path
    store: Path  # a complete store of the good v2.1 dataset
    digest: str  # of every file of it


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def vf_extract(views: Path, *args) -> object:
    """`vf extract ARGS --views VIEWS` with a fast random-initialised encoder; never a traceback."""
    res = CliRunner().invoke(app, ["extract", *map(str, args), "--views", str(views), *FAST])
    assert "Traceback" not in res.output, res.output
    return res


def extract(corpus: Corpus, *args) -> object:
    return vf_extract(corpus.views, *args)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The corpus and a complete store of the good v2.1 dataset. Every `vf extract` here shares
    one random-initialised encoder (each would build its own, seconds apiece)."""
    import features.dinov3 as dinov3

    base = tmp_path_factory.mktemp("bad")
    roots = bad.build(base / "corpus")
    views = base / "views.toml"
    assert f'camera = "{bad.CAMERA}"' in VIEWS_TOML
    views.write_text(VIEWS_TOML)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dinov3, "load_model", functools.cache(dinov3.load_model))
        store = base / "good.store"
        res = vf_extract(views, roots["v2.1"], "--out", store)
        assert res.exit_code == 0, res.output
        yield Corpus(roots, views, store, digest(store))


def datasets(corpus: Corpus, b: bad.Bad) -> list[Path]:
    return [corpus.roots["v2.1"], corpus.roots[b.name]] if b.beside else [corpus.roots[b.name]]


def check_refusal(res, corpus: Corpus, b: bad.Bad) -> str:
    """One line on stderr naming the dataset, episode, camera, file and problem."""
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith("error: dataset "), res.stderr
    root = corpus.roots[b.name]
    where = f"dataset {root}" + (f", episode {b.episode}" if b.episode is not None else "")
    assert line.startswith(f"error: {where}" + ("," if b.camera else ":")), line
    if b.camera:
        assert f"camera {bad.CAMERA}: " in line, line
    if b.file:
        assert b.file in line, line
    assert b.problem in line, line
    return line


@pytest.mark.parametrize("b", CASES)
def test_bad_dataset(corpus, tmp_path, b):
    out = tmp_path / "out"
    if b.outcome == "read":
        res = extract(corpus, *datasets(corpus, b), "--out", out)
        assert res.exit_code == 0, res.output
        store = open_store(out)
        assert list(store.episodes["episode_index"]) == b.kept and store.meta["skipped"] == []
        return
    # --force over a complete store: refused all the same, and the store is untouched
    shutil.copytree(corpus.store, out)
    refused = extract(corpus, *datasets(corpus, b), "--out", out, "--force")
    check_refusal(refused, corpus, b)
    assert digest(out) == corpus.digest
    assert not out.with_name(out.name + REPLACED).exists()
    assert out.with_name(out.name + REPLACING).exists() == b.decoded  # only once it was writing
    res = extract(corpus, *datasets(corpus, b), "--out", out, "--force", "--skip-bad-episodes")
    if b.outcome != "episode":
        check_refusal(res, corpus, b)
        assert digest(out) == corpus.digest
        return
    # the episode is skipped and listed; a replacement stopped while writing is resumed
    assert res.exit_code == 0, res.output
    store = open_store(out)
    assert list(store.episodes["episode_index"]) == b.kept
    (skipped,) = store.meta["skipped"]
    assert skipped["episode_index"] == b.episode and b.problem in skipped["reason"]
    assert skipped["root"] == str(corpus.roots[b.name])
    assert skipped["camera"] == (bad.CAMERA if b.camera else None)
    assert "skipped 1 episodes:" in res.stdout and b.problem in res.stdout
    assert ("resumed: " in res.stdout) == b.decoded
    assert not any(p.name.startswith(out.name + ".vf-") for p in tmp_path.iterdir())


def test_the_corpus_is_every_kind_of_problem():
    """The brief's list, and each outcome, has a dataset in the corpus."""
    outcomes = {b.outcome for b in bad.CORPUS}
    assert outcomes == {"dataset", "episode", "all-episodes", "read"}
    assert {b.base for b in bad.CORPUS} == {"v2.1", "v3.0"}
    assert any(b.decoded for b in bad.CORPUS) and any(b.beside for b in bad.CORPUS)
