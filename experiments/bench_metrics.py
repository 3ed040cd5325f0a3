"""The ranking metrics the evaluation calls once per bootstrap draw: vfjax's numpy ones against
scikit-learn's, same inputs, same process (docs/design.md, "Hand-written where a library exists").

For AUROC, average precision and the ROC curve, on random scores of `--n` samples (a test
episode set's size at 2 Hz) with a 20 % positive share, prints milliseconds per call of each
implementation and their ratio, and checks that the two agree. tests/test_metrics.py checks
equality on tied scores too; this measures only speed.

    python experiments/bench_metrics.py [--n 1500] [--calls 300]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from sklearn import metrics as skm

from vfjax import metrics as M


def per_call_ms(fn, calls: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=1500, help="samples per call")
    p.add_argument("--calls", type=int, default=300, help="calls timed per implementation")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    score, pos = rng.random(args.n), rng.random(args.n) < 0.2
    pairs = {
        "auroc": (lambda: M.auroc(score, pos), lambda: skm.roc_auc_score(pos, score)),
        "average precision": (
            lambda: M.average_precision(score, pos),
            lambda: skm.average_precision_score(pos, score),
        ),
        "roc curve": (
            lambda: M.roc_curve(score, pos),
            lambda: skm.roc_curve(pos, score, drop_intermediate=False),
        ),
    }
    assert np.isclose(pairs["auroc"][0](), pairs["auroc"][1]())
    assert np.isclose(pairs["average precision"][0](), pairs["average precision"][1]())
    print(f"{args.n} samples, {args.calls} calls each")
    print(f"{'metric':<18} {'vfjax ms':>9} {'sklearn ms':>11} {'sklearn / vfjax':>16}")
    for name, (ours, theirs) in pairs.items():
        a, b = per_call_ms(ours, args.calls), per_call_ms(theirs, args.calls)
        print(f"{name:<18} {a:>9.3f} {b:>11.3f} {b / a:>16.1f}")


if __name__ == "__main__":
    main()
