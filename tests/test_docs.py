"""The documentation a user reads: README.md, CHANGELOG.md and docs/.

Two checks on every page:

- no construction history: the project's pages say what the code does, with versions, commits,
  dates and files of the repository, not the numbered rounds, issues or sessions it was built
  in, and never a path outside the repository (the development machine's folders);
- every image and relative link resolves: its file part to a file or folder inside the
  repository, its anchor (where it has one and points at a markdown page) to a heading there.

The patterns are narrow on purpose. A websocket *session* of the live server, `--max-sessions`,
a *round trip*, an upstream project's issue or pull request (a line that links it on GitHub, or
"lerobot PR 1234", "PyAV issues") are legitimate text; `test_patterns_tell_history_from_text`
pins both sides. A line that must say one of these things anyway goes in ALLOWED with its reason.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted(
    [ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").rglob("*.md")],
    key=lambda p: p.relative_to(ROOT).as_posix(),
)

# (regular expression, what it catches); matched case-insensitively, one line at a time.
HISTORY = [
    (r"(?<![-\w])sessions? #?\d+", "a numbered session (not a --sessions flag)"),
    (r"\b(?:earlier|previous|prior|past|former|later|coming) sessions?\b", "sessions of work"),
    (
        r"\b(?:this|that|the|a|an|each|every|another|one) (?:development|work|working|coding) "
        r"sessions?\b",
        "a session of work",
    ),
    (
        r"\bsessions? (?:that|which|who) (?:wrote|ran|built|made|added|measured)\b",
        "sessions of work",
    ),
    (r"\b(?:this|another) session's (?:machine|work|figure|run)\b", "a session of work"),
    (r"\bissues? ?#?\d+", "an issue number"),
    (r"\(issues?\b", "an issue cited in brackets"),
    (r"\b(?:the|this|that) issue(?:'s)?\b", "the issue the work came from"),
    (r"\b(?:round|sprint|milestone|iteration) #?\d+\b", "a numbered round of development"),
    (r"\bthis stop(?:'s)?\b", "a stop of development"),
    (r"\b(?:the|shared|task|design) brief\b|\bbrief's\b", "the brief the work came from"),
    (r"\bdesign card\b", "the design card, a document outside the repository"),
    (r"\banother engineer\b", "the people working beside it"),
    (r"(?<![\w.])\.\./shared\b", "a path outside the repository"),
    (r"(?<![\w:/.~-])/(?:work|home|root|tmp|mnt|scratch|Users)/", "a path outside the repository"),
]
HISTORY_RE = [(re.compile(p, re.IGNORECASE), why) for p, why in HISTORY]
# An upstream project's issue or pull request, linked: the issue patterns do not apply there.
UPSTREAM_LINK = re.compile(r"https://github\.com/[\w.-]+/[\w.-]+/(?:issues|pull)/\d+")
ISSUE_WHYS = {"an issue number", "an issue cited in brackets", "the issue the work came from"}
# Named upstream projects whose issues or pull requests a page may cite without a link.
UPSTREAM_NAMES = re.compile(
    r"\b(?:github|upstream|lerobot|openpi|jax|jaxlib|xla|flax|optax|orbax|tensorstore|torch|"
    r"pytorch|transformers|timm|pyav|ffmpeg|mujoco|gym-aloha|ray|rerun|websockets|aiohttp|"
    r"playwright|huggingface_hub|uv|pytest|hypothesis)(?:'s)?\s+(?:issues?|prs?|pull requests?)\b",
    re.IGNORECASE,
)

# (page, exact fragment of the line, why it stays): none today.
ALLOWED: list[tuple[str, str, str]] = []


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def history_problems(text: str, page: str = "") -> list[str]:
    """Each line of `text` that reads as construction history: `LINE: why: the match`."""
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if any(p == page and fragment in line for p, fragment, _ in ALLOWED):
            continue
        for pattern, why in HISTORY_RE:
            for m in pattern.finditer(line):
                if why in ISSUE_WHYS and (
                    UPSTREAM_LINK.search(line) or UPSTREAM_NAMES.search(line)
                ):
                    continue
                out.append(f"{page}:{n}: {why}: {m.group(0)!r} in: {line.strip()}")
    return out


def test_pages_exist():
    for name in ("README.md", "CHANGELOG.md", "LICENSE", "CITATION.cff"):
        assert (ROOT / name).is_file(), name
    assert len(PAGES) > 3


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_no_construction_history(page):
    problems = history_problems(page.read_text(encoding="utf-8"), rel(page))
    assert not problems, "construction history:\n" + "\n".join(problems)


def test_patterns_tell_history_from_text():
    history = [
        "Runs made before it (session 9 and earlier) used the old draws.",
        "In the earlier sessions the program was slower.",
        "no device was lent to the sessions that wrote this page",
        "the experiment of issue 123 in one command",
        "a change (issue 456)",
        "follows the issue's reading",
        "### Where the issue was silent",
        "Round 7 added a command.",
        "this stop's figure",
        "As in the shared brief: the names",
        "## Where the brief is silent",
        "the design card's names",
        "while another engineer's job ran beside it",
        "a page beside the clone (`../" + "shared/notes.md`)",
        "3 skipped (no `../" + "shared/` there)",
        "vf sim --out /" + "tmp/x",
        "see /" + "work/x/docs",
        "in /" + "home/user/data",
    ]
    text = [
        "every session, its latest camera frames, `V_mc` and `p_fail` over the last minute",
        "At most `--max-sessions` sessions (the next gets an error message and close code 1013)",
        "two sessions of a critic with random weights: the first session on, off, on",
        "the session's window is left as it was, and this session and every other go on",
        "the client's round trip `latency_ms`",
        "`stress_serve.py --sessions 1,4,8,16` and `vf serve --max-sessions 32`",
        "interleaved round by round, the median round's images per second",
        "deadlock on such an exit once torchvision is imported (PyAV issues about it)",
        "lerobot PR 1234 changed the episode table",
        "[jax issue](https://github.com/jax-ml/jax/issues/12345): the issue is upstream",
        "a GitHub issue #42 of lerobot's",
        "`vf serve` answers `GET /monitor/snapshot`",
        "`file:///path`, `gs://bucket/path`",
        "the user's cache folder (`~/.cache/vfjax/`)",
        "the fix for this is in place",
        "`../README.md` from docs/",
        "A brief look at the store",
    ]
    for line in history:
        assert history_problems(line), line
    for line in text:
        assert not history_problems(line), (line, history_problems(line))


# ------------------------------------------------------------------------- links and images

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)
LINK = re.compile(r"(!?)\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"<(img|a)\b[^>]*?\b(?:src|href)=[\"']([^\"']+)[\"']", re.IGNORECASE)
SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.IGNORECASE)
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def prose(text: str) -> str:
    """The text without fenced code blocks and inline code (which hold no links)."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def links(text: str) -> list[tuple[bool, str]]:
    """(is an image, target) for every markdown or HTML link and image of the page's prose."""
    body = prose(text)
    found = [(bang == "!", target) for bang, target in LINK.findall(body)]
    found += [(tag.lower() == "img", target) for tag, target in HTML_SRC.findall(body)]
    return found


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation but `-` and `_` dropped, spaces
    to hyphens (markup characters go with the punctuation)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text only
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading's anchor on a markdown page, duplicates numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", page.read_text(encoding="utf-8")).splitlines():
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def link_problems(page: Path) -> list[str]:
    out = []
    for image, target in links(page.read_text(encoding="utf-8")):
        if SCHEME.match(target):  # https:, mailto:, ...: not the repository's
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        kind = "image" if image else "link"
        try:
            dest.relative_to(ROOT)
        except ValueError:
            out.append(f"{rel(page)}: {kind} {target!r} points outside the repository")
            continue
        if not dest.exists():
            out.append(f"{rel(page)}: {kind} {target!r}: no such file {dest.relative_to(ROOT)}")
        elif image and not dest.is_file():
            out.append(f"{rel(page)}: image {target!r} is not a file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            out.append(f"{rel(page)}: {kind} {target!r}: no heading #{anchor} in {rel(dest)}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_links_and_images_resolve(page):
    problems = link_problems(page)
    assert not problems, "\n".join(problems)


def test_readme_shows_the_demo_figure():
    images = [t for image, t in links((ROOT / "README.md").read_text(encoding="utf-8")) if image]
    assert "docs/img/demo_signatures.png" in images
    assert all((ROOT / t).is_file() for t in images)


def test_link_parsing():
    page = (
        "See [the docs](docs/a.md#b-c), ![fig](img/x.png) and [x](https://e.org).\n"
        "`[not](a/link.md)` and\n```\n[not](either.md)\n```\n"
        '<img src="img/y.png" width="50%"> <a href="b.md">b</a>\n'
    )
    assert links(page) == [(False, "docs/a.md#b-c"), (True, "img/x.png"),
                           (False, "https://e.org"), (True, "img/y.png"), (False, "b.md")]  # fmt: skip
    assert slug("Episodes in rerun (`--rrd`)") == "episodes-in-rerun---rrd"
    assert slug("Timings of `make demo` and `make test`, by date") == (
        "timings-of-make-demo-and-make-test-by-date"
    )
    assert slug("The README's two commands") == "the-readmes-two-commands"
    assert slug("On a GPU: make bench-gpu") == "on-a-gpu-make-bench-gpu"
