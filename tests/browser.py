"""A real browser for the browser tests: Debian's system Chromium (installed by `make setup`, as
FFmpeg is) driven by Playwright. Playwright's own browser download comes from outside the package
registries, so the tests launch the system executable by its path.

    with chromium_page() as (page, console):
        page.goto(url)
        ...
        assert not console.errors, console.errors

`console` gathers every console message and page error of the page; `console.errors` are the
ones a test must not see (console.error, uncaught exceptions, failed requests the page made).
`VFJAX_SCREENSHOT_DIR=DIR` makes `screenshot(page, name)` also keep a copy there (the README's
figures are taken so).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def chromium_executable() -> str:
    """The system Chromium: $VFJAX_CHROMIUM, else the first of CANDIDATES on PATH."""
    exe = os.environ.get("VFJAX_CHROMIUM") or next(
        (p for p in map(shutil.which, CANDIDATES) if p), None
    )
    if not exe:
        pytest.fail(
            "no Chromium on PATH: `make setup` installs Debian's `chromium` as root "
            "(apt-get install chromium), or set VFJAX_CHROMIUM to its executable"
        )
    return exe


@dataclass
class Console:
    messages: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


@contextlib.contextmanager
def chromium_page(viewport=(1280, 800)):
    """A fresh headless Chromium page; yields `(page, console)`; the browser is closed after."""
    from playwright.sync_api import sync_playwright

    console = Console()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=chromium_executable(),
            headless=True,
            # Containers run as root without user namespaces: Chromium's sandbox cannot start.
            args=[
                "--no-sandbox",
                "--disable-dev-shm-usage",
                "--autoplay-policy=no-user-gesture-required",
            ],
        )
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})

            def on_console(msg):
                text = f"{msg.type}: {msg.text}"
                console.messages.append(text)
                if msg.type == "error":
                    console.errors.append(text)

            page.on("console", on_console)
            page.on("pageerror", lambda exc: console.errors.append(f"pageerror: {exc}"))
            page.on(
                "requestfailed",
                lambda req: console.errors.append(f"requestfailed: {req.url} {req.failure}"),
            )
            yield page, console
        finally:
            browser.close()


def screenshot(page, path: Path, name: str) -> Path:
    """Save a screenshot of the page to `path / name` (and to $VFJAX_SCREENSHOT_DIR when set)."""
    out = Path(path) / name
    page.screenshot(path=str(out), full_page=False)
    keep = os.environ.get("VFJAX_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(out, Path(keep) / name)
    return out
