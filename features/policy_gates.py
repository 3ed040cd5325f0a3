"""The second policy A/B's statistics, gates and pre-registration (experiments/exp_policy_ab2.py).

Outcomes are paired: every arm's policy of seed s runs the same trials (the same initial poses,
in the same order), so an arm's outcome is a [seeds, trials] array and two arms' cells pair.

Gates are positive controls scored before any critic output exists: G1 the policy is
competent on clean data, G2 the dirty data hurt it (clean-only beats uniform), G3 the mechanism
(removing the freeze frames, the oracle, beats IWR, and IWR's failures are deadlocks after the
lift). `gate.json` records each check; `require_passed` is what the experiment calls before it
computes a single critic weight.

Tests: exact McNemar (policy_ab.mcnemar_exact) on the pooled pairs; a seed-level sign-flip
permutation test (every one of the 2^S sign flips of the per-seed differences, exact); Holm's
step-down adjustment over the secondary arms; a conditional exact interval on the difference
of paired proportions (Clopper-Pearson on the share of discordant pairs the variant wins).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from features.policy_ab import mcnemar_exact

GATE_ARMS = ("clean-only", "uniform", "iwr", "oracle")
SCORED_ARMS = ("vf-mask", "soft", "awr", "oracle-late50")
CONTROL = "iwr"
PRIMARY = "vf-mask"


@dataclass(frozen=True)
class Gates:
    """The gates' thresholds (fixed by the pre-registration)."""

    oracle_min: float = 0.80  # G1: oracle completion at least this
    clean_only_min: float = 0.75  # G1: clean-only completion at least this
    dirty_min: float = 0.15  # G2: clean-only - uniform at least this (share of trials)
    dirty_p: float = 0.01  # G2: exact McNemar p below this
    mechanism_min: float = 0.20  # G3: oracle - IWR at least this
    mechanism_p: float = 0.001  # G3: exact McNemar p below this
    seeds_ahead: float = 7 / 8  # G3: oracle ahead of IWR in at least this share of seeds
    deadlock_share: float = 0.5  # G3: at least this share of IWR's failures are deadlocks
    deadlock_s: float = 5.0  # a deadlock: motionless for this long after the lift


class GateError(RuntimeError):
    """The gates are missing or did not pass: no critic arm may be trained."""


def outcome(records: list[dict], key: str = "success") -> tuple[list[int], np.ndarray]:
    """An arm's trial records (one per seed) -> (seeds, [seeds, trials] array of `key`)."""
    rs = sorted(records, key=lambda r: r["seed"])
    return [r["seed"] for r in rs], np.array([[t[key] for t in r["trials"]] for r in rs])


def _check(what: str, value: float, need: str, passed: bool) -> dict:
    return {"what": what, "value": value, "need": need, "passed": bool(passed)}


def evaluate_gates(arms: dict[str, list[dict]], gates: Gates = Gates()) -> dict:
    """gate.json's content from the gate arms' trial records: per gate its checks, and which
    gates failed and why. Raises ValueError if the arms do not pair (seeds or initial poses)."""
    missing = [a for a in GATE_ARMS if a not in arms]
    if missing:
        raise ValueError(f"no trials of gate arm(s) {', '.join(missing)}")
    seeds, ok = {}, {}
    for a in GATE_ARMS:
        seeds[a], ok[a] = outcome(arms[a])
        _, poses = outcome(arms[a], "objects")
        _, ref = outcome(arms[GATE_ARMS[0]], "objects")
        if (
            seeds[a] != seeds[GATE_ARMS[0]]
            or poses.shape != ref.shape
            or not np.array_equal(poses, ref)
        ):
            raise ValueError(f"gate arm {a}'s trials do not pair with {GATE_ARMS[0]}'s")
    ok = {a: v.astype(bool) for a, v in ok.items()}
    rate = {a: float(v.mean()) for a, v in ok.items()}
    g = gates
    checks: dict[str, list[dict]] = {}
    checks["G1"] = [
        _check("oracle completion", rate["oracle"], f">= {g.oracle_min}",
               rate["oracle"] >= g.oracle_min),
        _check("clean-only completion", rate["clean-only"], f">= {g.clean_only_min}",
               rate["clean-only"] >= g.clean_only_min),
    ]  # fmt: skip
    dirty = mcnemar_exact(ok["uniform"], ok["clean-only"])
    d2 = rate["clean-only"] - rate["uniform"]
    checks["G2"] = [
        _check("clean-only - uniform", d2, f">= {g.dirty_min}", d2 >= g.dirty_min - 1e-12),
        _check("McNemar p (clean-only vs uniform)", dirty["p"], f"< {g.dirty_p}",
               dirty["p"] < g.dirty_p),
    ]  # fmt: skip
    mech = mcnemar_exact(ok["iwr"], ok["oracle"])
    d3 = rate["oracle"] - rate["iwr"]
    ahead = int((ok["oracle"].sum(1) > ok["iwr"].sum(1)).sum())
    need_ahead = math.ceil(g.seeds_ahead * len(seeds["iwr"]) - 1e-9)
    _, still = outcome(arms["iwr"], "still_after_lift_s")
    fails = ~ok["iwr"]
    dead = float((still[fails] >= g.deadlock_s).mean()) if fails.any() else float("nan")
    checks["G3"] = [
        _check("oracle - IWR", d3, f">= {g.mechanism_min}", d3 >= g.mechanism_min - 1e-12),
        _check("McNemar p (oracle vs IWR)", mech["p"], f"< {g.mechanism_p}",
               mech["p"] < g.mechanism_p),
        _check("seeds with oracle ahead of IWR", ahead, f">= {need_ahead} of {len(seeds['iwr'])}",
               ahead >= need_ahead),
        _check(f"share of IWR's failures motionless >= {g.deadlock_s:g} s after the lift", dead,
               f">= {g.deadlock_share}", fails.any() and dead >= g.deadlock_share),
    ]  # fmt: skip
    gates_out = {}
    for name, cs in checks.items():
        bad = [c for c in cs if not c["passed"]]
        why = "; ".join(f"{c['what']} {_num(c['value'])}, needs {c['need']}" for c in bad)
        gates_out[name] = {"passed": not bad, "checks": cs, "why": why}
    failed = [n for n, r in gates_out.items() if not r["passed"]]
    return {
        "passed": not failed,
        "failed": failed,
        "gates": gates_out,
        "completion": rate,
        "seeds": seeds["iwr"],
        "trials_per_seed": int(ok["iwr"].shape[1]),
        "thresholds": asdict(gates),
        "mcnemar": {"clean-only vs uniform": dirty, "oracle vs iwr": mech},
    }


def _num(x) -> str:
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def gate_message(gate: dict) -> str:
    """One line: which gates failed and why, or that all passed."""
    if gate["passed"]:
        return "gates passed: " + ", ".join(gate["gates"])
    return "gate(s) failed: " + "; ".join(
        f"{n} ({gate['gates'][n]['why']})" for n in gate["failed"]
    )


def write_gate(path: Path, gate: dict, prereg_sha256: str) -> None:
    """gate.json: the gates' record and the SHA-256 of the pre-registration it was computed
    under (`register`'s return)."""
    path.write_text(json.dumps({**gate, "prereg_sha256": prereg_sha256}, indent=1) + "\n")


def require_passed(path: Path, prereg: Path | None = None) -> dict:
    """gate.json's content if every gate passed under the pre-registration `prereg` (default:
    prereg.json beside it); GateError (naming the failed gates) if not, if the gates were never
    computed, or if they were computed under another pre-registration (or none)."""
    prereg = path.parent / "prereg.json" if prereg is None else prereg
    if not path.exists():
        raise GateError(f"{path}: no gates computed; the gate arms come first")
    try:
        gate = json.loads(path.read_text())
        passed = gate["passed"]
    except (ValueError, KeyError, TypeError) as e:
        raise GateError(f"{path}: not a gate record ({e})") from None
    if not prereg.exists():
        raise GateError(f"{prereg}: no pre-registration, so {path} cannot count; no critic arm")
    sha = hashlib.sha256(prereg.read_bytes()).hexdigest()
    if gate.get("prereg_sha256") != sha:
        raise GateError(f"{path}: computed under pre-registration {gate.get('prereg_sha256')}, "
                        f"not {prereg}'s {sha}; no critic arm is trained")  # fmt: skip
    if passed is not True:
        raise GateError(f"{path}: {gate_message(gate)}; no critic arm is trained")
    return gate


# -- tests ---------------------------------------------------------------------------------


def sign_flip_p(diffs: np.ndarray) -> float:
    """Two-sided exact p of the per-seed differences' mean under the null that each seed's sign
    is a coin flip: the share of the 2^S sign flips whose |mean| is at least the observed."""
    d = np.asarray(diffs, dtype=np.float64)
    if d.ndim != 1 or not len(d) or len(d) > 20:
        raise ValueError(f"need 1 to 20 per-seed differences, got shape {d.shape}")
    observed = abs(d.mean())
    flips = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
    means = np.abs(flips @ d) / len(d)
    return float((means >= observed - 1e-12).mean())


def holm(pvalues: dict[str, float]) -> dict[str, float]:
    """Holm's step-down adjusted p-values (monotone, at most 1)."""
    order = sorted(pvalues, key=lambda k: pvalues[k])
    m, out, running = len(order), {}, 0.0
    for i, k in enumerate(order):
        running = max(running, min(1.0, (m - i) * pvalues[k]))
        out[k] = running
    return out


def _binom_cdf(k: int, n: int, p: float) -> float:
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion k / n, by bisection."""
    if n == 0:
        return (0.0, 1.0)
    a = (1 - level) / 2

    def solve(f, lo=0.0, hi=1.0):  # f increasing in p, root of f(p) = 0
        for _ in range(80):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
        return (lo + hi) / 2

    low = 0.0 if k == 0 else solve(lambda p: (1 - _binom_cdf(k - 1, n, p)) - a)
    high = 1.0 if k == n else solve(lambda p: a - _binom_cdf(k, n, p))
    return (low, high)


def paired_interval(only_variant: int, only_control: int, pairs: int, level: float = 0.95):
    """Conditional exact interval of the difference of paired completion rates: given the
    discordant pairs d, the difference is (d / pairs)(2 theta - 1), theta the share of them the
    variant wins, with theta's Clopper-Pearson interval."""
    d = only_variant + only_control
    lo, hi = clopper_pearson(only_variant, d, level)
    return (d / pairs * (2 * lo - 1), d / pairs * (2 * hi - 1))


def compare(variant: list[dict], control: list[dict], alpha: float = 0.05) -> dict:
    """A variant arm against the control on paired trials: rates, difference, exact McNemar,
    sign-flip p over seeds, the conditional exact interval, per-seed completions, and whether
    it counts as a win (both tests below alpha, the variant ahead)."""
    sv, a = outcome(variant)
    sc, b = outcome(control)
    if sv != sc or a.shape != b.shape:
        raise ValueError("variant and control trials do not pair (seeds or trial counts)")
    if not np.array_equal(outcome(variant, "objects")[1], outcome(control, "objects")[1]):
        raise ValueError("variant and control trials do not share initial poses")
    a, b = a.astype(bool), b.astype(bool)
    mc = mcnemar_exact(b.ravel(), a.ravel())
    per_seed = (a.mean(1) - b.mean(1)).tolist()
    flip = sign_flip_p(np.array(per_seed))
    diff = float(a.mean() - b.mean())
    return {
        "variant": float(a.mean()), "control": float(b.mean()), "difference": diff,
        "mcnemar": mc, "sign_flip_p": flip,
        "interval": paired_interval(mc["only_variant"], mc["only_control"], a.size),
        "per_seed": {int(s): [int(x), int(y)] for s, x, y in zip(sv, a.sum(1), b.sum(1),
                                                                strict=True)},
        "win": bool(diff > 0 and mc["p"] < alpha and flip < alpha),
    }  # fmt: skip


# -- pre-registration ------------------------------------------------------------------------


def canonical(doc: dict) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


def register(path: Path, doc: dict) -> str:
    """Write the pre-registration `doc` at `path` (first run) or check that it is the one
    there (a resumed run); returns its SHA-256. ValueError naming the fields that differ."""
    data = canonical(doc)
    if path.exists():
        old = json.loads(path.read_text())
        if old != json.loads(data):
            changed = sorted(k for k in set(old) | set(doc) if old.get(k) != doc.get(k))
            raise ValueError(
                f"{path} registers a different design (fields {', '.join(changed)}); "
                "a new design needs a new --out"
            )
        return hashlib.sha256(path.read_bytes()).hexdigest()
    path.write_bytes(data)
    return hashlib.sha256(data).hexdigest()
