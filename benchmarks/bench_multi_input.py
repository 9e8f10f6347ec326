"""The Ackermann-family methods on the two-input plant: eigenvalue error by method, target and seed.

Run from the repository root::

    python benchmarks/bench_multi_input.py                       # default budgets
    python benchmarks/bench_multi_input.py --max-epochs 2000 --patience 1000
    python benchmarks/bench_multi_input.py --methods sl sn --seeds 0 1

On :func:`systems.coupled_oscillators` (J = 2 inputs, D = 4), for three
four-pole target sets and the given seeds, every method designs all its jobs
as one batch (:func:`koopman_place.design_many`, SN fits shared by seed
between ``sn``, ``koopman`` and ``pathwise``), and each controller is
evaluated by ``ctrl.evaluate(n_runs=50, seed=10000 + seed)``: paired runs,
the same for every method. Prints the error per job, the mean per method
and per target, and the wall time per method. Single-threaded torch.
"""

import argparse
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from koopman_place import design_many  # noqa: E402
from koopman_place.specs import poles_from_spec  # noqa: E402

#: Three four-pole sets, as ((|z|, arg z) of each pair or (r,) of a real pole).
TARGETS = {
    "A": [(0.96, 0.2), (0.9, 0.1)],
    "B": [(0.9, 0.3), (0.8, 0.2)],
    "C": [(0.96, 0.1), (0.85,), (0.8,)],
}
METHODS = ("sl", "sn", "linearize", "koopman", "pathwise")


def target_poles(spec):
    out = []
    for part in spec:
        if len(part) == 2:
            out.extend(poles_from_spec(magnitude=part[0], angle=part[1]))
        else:
            out.append(complex(part[0]))
    return np.array(out, dtype=complex)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--max-epochs", type=int, default=None)
    ap.add_argument("--patience", type=int, default=None)
    ap.add_argument("--pathwise-steps", type=int, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    budget = {k: v for k, v in (("max_epochs", args.max_epochs), ("patience", args.patience),
                                ("pathwise_steps", args.pathwise_steps)) if v is not None}
    plant = systems.coupled_oscillators()
    jobs, names = [], []
    for name, spec in TARGETS.items():
        for seed in args.seeds:
            jobs.append((target_poles(spec), seed))
            names.append(name)
    print(f"plant {plant.name}: J = {plant.n_inputs}, D = {plant.n_outputs}; budget {budget or 'defaults'}")
    for name, spec in TARGETS.items():
        print(f"  target {name}: {np.round(target_poles(spec), 4)}")
    sn_fits = {}
    table = {}
    for method in args.methods:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            ctrls = design_many(plant, jobs, method, sn_fits=sn_fits, progress=False, **budget)
        wall = time.perf_counter() - t0
        errs = np.array([c.evaluate(n_runs=50, seed=10000 + s) for c, (_, s) in zip(ctrls, jobs)])
        table[method] = errs
        extra = ""
        if method in ("koopman", "pathwise"):
            extra = "  starts " + ", ".join(str(c.info.get("init")) for c in ctrls) + \
                    "  stop epochs " + ", ".join(str(c.info.get("stop_epoch")) for c in ctrls)
        print(f"{method:>10s}: mean {errs.mean():.4f}  per job "
              + " ".join(f"{e:.4f}" for e in errs) + f"  ({wall:.0f} s){extra}", flush=True)
    print("\nmean error per target (rows) and method (columns)")
    print("target " + " ".join(f"{m:>10s}" for m in table))
    for name in TARGETS:
        sel = [i for i, n in enumerate(names) if n == name]
        print(f"{name:>6s} " + " ".join(f"{table[m][sel].mean():10.4f}" for m in table))
    print("  all  " + " ".join(f"{table[m].mean():10.4f}" for m in table))
    if "koopman" in table:
        for ref in ("sl", "sn"):
            if ref in table:
                wins = int((table["koopman"] <= table[ref]).sum())
                print(f"koopman <= {ref} on {wins} of {len(jobs)} jobs")


if __name__ == "__main__":
    main()
