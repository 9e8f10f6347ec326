"""Wall time of one design at the defaults, split into its parts, against a reference epoch.

Run from the repository root::

    python benchmarks/bench_design.py                 # Van der Pol, 0.96 e^{+-0.2i}, seed 0
    python benchmarks/bench_design.py --method pathwise
    python benchmarks/bench_design.py --method pathwise --options '{"pathwise_starts": 2}'

It measures, in one process and one thread:

- the reference: one straightforward policy-gradient epoch (solve_ivp per run
  and step, the torch policy per step, a numpy Hankel DMD loop), from
  ``bench_engine.py``;
- the identification data (compiled RK4 path, decision D11) and, for
  comparison, the same data by CVODES;
- the SN fit alone (``identify_sn``);
- one whole ``design_pole_placement`` at the defaults, for the REINFORCE
  learner ("koopman") and the pathwise learner ("pathwise"), with the epochs
  it ran and the time per epoch of its training loop.

Every time is printed in seconds and as a multiple of the reference epoch
measured in the same run, so the figures compare across machines.
Targets (issue "a design in seconds"): design <= 10 s, SN fit <= 3.5 s,
single epoch <= 2 ms.
"""

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
import koopman_place as kp  # noqa: E402
from koopman_place.identification import identification_data  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_engine import _koopman, _TorchPolicy, reference_epoch  # noqa: E402

LAM = 0.96 * np.exp(0.2j)
POLES = [LAM, np.conj(LAM)]


def _timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def _reference_epoch_time(n):
    plant = systems.vanderpol()
    module = _TorchPolicy(_koopman(1))
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    reference_epoch(plant, module, opt, rng)
    times = []
    for _ in range(n):
        _, dt = _timed(reference_epoch, plant, module, opt, rng)
        times.append(dt)
    return float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", nargs="+", default=["koopman", "pathwise"])
    ap.add_argument("--reference-epochs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--options", default="{}",
                    help='JSON DesignOptions overrides, e.g. \'{"pathwise_starts": 2}\'')
    args = ap.parse_args()
    overrides = json.loads(args.options)
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", UserWarning)
    plant = systems.vanderpol()
    opts = kp.DesignOptions()
    kp.design_pole_placement(plant, POLES, method="sl", n_sequences=2)   # compile once

    ref = _reference_epoch_time(args.reference_epochs)
    print(f"reference epoch (bench_engine.py, straightforward): {ref:8.3f} s  = 1 unit")

    def line(what, seconds, target=None):
        t = "" if target is None else f"   (target <= {target:g} s)"
        print(f"{what:<58} {seconds:8.3f} s  = {seconds / ref:8.3f} reference epochs{t}")

    _, t_data = _timed(identification_data, plant, [args.seed], opts.n_sequences, opts.T)
    line("identification data, 100 x 200 steps, compiled RK4", t_data)
    _, t_cv = _timed(identification_data, plant, [args.seed], opts.n_sequences, opts.T,
                     integrator="cvodes")
    line("identification data, CVODES (data_integrator='cvodes')", t_cv)
    _, t_sn = _timed(kp.identify_sn, plant, [args.seed], 2, opts)
    line("SN fit (identify_sn), defaults", t_sn, 3.5)
    from koopman_place.koopman import sn_fits_for
    _, t_sn3 = _timed(sn_fits_for, plant, [(np.array(POLES), args.seed)], opts, {},
                      restarts=opts.sn_restarts)
    line(f"SN fits of one design: best of {opts.sn_restarts} (D21)", t_sn3, 3.5)

    for method in args.method:
        ctrl, t = _timed(kp.design_pole_placement, plant, POLES, method=method, seed=args.seed,
                         **overrides)
        info = ctrl.info
        # Starts trained side by side (D23) share the epochs of one training loop.
        n = max(int(info.get("engine_epochs") or info.get("epochs_trained")
                    or info.get("stop_epoch") or 0), 1)
        t_init = info.get("init_wall_time")
        line(f"design_pole_placement(method={method!r}), {args.options if overrides else 'defaults'}",
             t, 10)
        if t_init is not None:
            line("  of which: start (data, SN fit, candidates, selection)", t_init)
            line(f"  of which: training, {n} epochs ({info.get('restarts', 0)} restart(s))",
                 t - t_init)
            per = (t - t_init) / n
            print(f"  {'time per training epoch (incl. validation)':<56} {per * 1e3:8.3f} ms = "
                  f"{per / ref:8.5f} reference epochs   (target <= 2 ms for REINFORCE)")
        err = ctrl.evaluate(n_runs=50, seed=10_000 + args.seed)
        print(f"  start {info.get('init')!r}, stop {info.get('stop_reason')!r} at "
              f"{info.get('stop_epoch')}, "
              f"best at {info.get('best_epoch')}; evaluation error (50 runs, seed "
              f"{10_000 + args.seed}): {err:.4f}")


if __name__ == "__main__":
    main()
