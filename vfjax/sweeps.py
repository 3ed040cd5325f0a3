"""Named sweeps for `vf sweep --sweep NAME` (see vfjax/sweep.py for the format)."""

from vfjax.config import ABLATION_SHAPES
from vfjax.sweep import Group, Sweep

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
                "Manual vs manual + intervention labels (Table IV) across the takeover share and "
                "two seeds: use_takeovers off, or on with shares 0.1, 0.2, 0.3."
            ),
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
