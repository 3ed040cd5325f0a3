"""A sweep's definition (`Sweep`, `Group`) and the named sweeps of `vf sweep --sweep NAME`.

No jax here, so that `vf sweep`'s arguments (a sweep name, a typo) are checked before the JAX
core loads; `vfjax.sweep.run_sweep` trains one.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any

from vfjax.config import ABLATION_SHAPES
from vfjax.formats.errors import VfError


@dataclass(frozen=True)
class Group:
    name: str
    overrides: tuple[str, ...] = ()  # static: "section.field=value" for this group's program
    members: tuple[dict[str, Any], ...] = ({},)  # traced: values of vfjax.train.FIELDS


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    groups: tuple[Group, ...]
    base: str = "paper-main"  # configuration the overrides apply to


SWEEPS = {
    s.name: s
    for s in (
        Sweep(
            name="label-ablation",
            description=(
                "The labeling-scheme comparison (Table III): the five failure shapes, same "
                "initialisation (seed 0), one vmapped program."
            ),
            groups=(
                Group("shapes", members=tuple({"shape": s, "seed": 0} for s in ABLATION_SHAPES)),
            ),
            base="paper-label-ablation",
        ),
        Sweep(
            name="seq-len",
            description="The window length, the paper's most impactful hyperparameter: 8, 16, 32, 64.",
            groups=tuple(
                Group(f"seq_len-{n}", overrides=(f"model.seq_len={n}",)) for n in (8, 16, 32, 64)
            ),
        ),
        Sweep(
            name="seeds",
            description="A five-seed ensemble of the configuration (the deployed detector averages seeds).",
            groups=(Group("seeds", members=tuple({"seed": s} for s in range(5))),),
        ),
        Sweep(
            name="hil-grid",
            description=(
                "Manual vs manual + intervention labels (Table IV) across the intervention "
                "share and two seeds, on paper-hil: use_takeovers off, or on with shares 0.1, "
                "0.2, 0.3 (one program, so one split: experiments/exp_hil.py runs the paper's "
                "protocol, with a held-out HIL set and a baseline that never sees it)."
            ),
            base="paper-hil",
            groups=(
                Group(
                    "hil",
                    members=tuple({"use_takeovers": False, "seed": s} for s in (0, 1))
                    + tuple(
                        {"use_takeovers": True, "takeover_share": share, "seed": s}
                        for share in (0.1, 0.2, 0.3)
                        for s in (0, 1)
                    ),
                ),
            ),
        ),
    )
}


class SweepError(VfError):
    """A sweep name or sweep file that cannot be used."""


def get_sweep(name: str, sweeps: dict[str, Sweep] | None = None, where: str = "vfjax.sweeps"):
    """The sweep `name` of `sweeps` (default: the named ones), with a 'did you mean'."""
    sweeps = SWEEPS if sweeps is None else sweeps
    if name not in sweeps:
        close = difflib.get_close_matches(name, sweeps, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise SweepError(f"unknown sweep {name!r} in {where} (known: {', '.join(sweeps)}){hint}")
    return sweeps[name]
