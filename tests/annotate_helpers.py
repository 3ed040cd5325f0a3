"""What the `vf annotate` test modules share (tests/test_annotate_tables.py, _api.py and
_browser.py): the task, the tiny datasets' episode lengths and rate, the tables on disk, and a
run as `vf annotate --run` reads it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vfjax.formats.stages import get_task

TASK = get_task("transfer-cube")
LENGTHS = (20, 30, 25)  # at 10 fps: 2 s, 3 s, 2.5 s; one v3.0 file holds all three
FPS = 10


def tables(root: Path) -> dict[str, bytes | None]:
    d = root / "annotations"
    return {
        n: (d / n).read_bytes() if (d / n).exists() else None
        for n in ("failures.csv", "intervals.csv", "severity.csv")
    }


def write_run(run: Path, root: Path) -> Path:
    """A run directory as `vf train` + `vf eval` leave it, as far as `vf annotate` reads it:
    assets.json naming the store's datasets, eval/predictions.parquet (the project's writer)
    and eval/metrics.json's alert rule. Episode 1 rises to p_fail 0.4, episode 2 to 0.9 from
    1.0 s (sustained from the sample at 1.2 s), episode 0 has no predictions."""
    from vfjax.formats.predictions import PREDICTION_COLUMNS, write_predictions

    rows = []
    for e, peak, rise in ((1, 0.4, 1.0), (2, 0.9, 1.0)):
        for t in np.arange(0, LENGTHS[e] / FPS, 0.2):
            p = peak if t >= rise else 0.1
            rows.append((e, t, 1 - p, p))
    n = len(rows)
    cols = {c: np.zeros(n) for c in PREDICTION_COLUMNS}
    cols["dataset"] = np.zeros(n, np.int64)
    cols["episode_index"] = np.array([r[0] for r in rows], np.int64)
    cols["episode"] = cols["episode_index"]
    cols["timestamp"] = np.array([r[1] for r in rows])
    cols["v_mc"] = np.array([r[2] for r in rows])
    cols["p_fail"] = np.array([r[3] for r in rows])
    cols["source"] = np.array(["rollout"] * n)
    cols["split"] = np.array(["val"] * n)
    cols["takeover"] = np.zeros(n, bool)
    write_predictions(cols, run / "eval" / "predictions.parquet")
    (run / "eval" / "metrics.json").write_text(
        json.dumps({"alert": {"threshold": 0.5, "sustain_samples": 2}})
    )
    sources = [{"root": str(root), "n_episodes": len(LENGTHS)}]
    (run / "assets.json").write_text(
        json.dumps({"store": {"url": "x", "meta": {"sources": sources}}})
    )
    return run
