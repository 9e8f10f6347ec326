"""The compiled closed loop, several runs per step (lanes) against one run at a time, same run.

Run from the repository root::

    python benchmarks/bench_lanes.py                # 300 runs x 200 steps, lanes 1, 4, 8, 16
    python benchmarks/bench_lanes.py --runs 30

For each paper plant, the closed loop of 30 ReLU policies (D -> 8 -> 2 -> J)
over 300 runs of 200 steps, with measurement and exploration noise, by the
one-run driver (``lanes=1``, the reference) and by the lane drivers. It
checks that the outputs are bitwise the same and prints the wall time
(median of 7) and the speed-up over the reference. It also times the
pathwise adjoint with one and eight lanes, and the REINFORCE score rollout
(``closed_loop_score``) against the plain closed loop it extends.
Single-threaded.
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from koopman_place.nn import flatten_layers, mlp_init  # noqa: E402
from koopman_place.pathwise import AdjointSimulator  # noqa: E402
from koopman_place.simulator import FastSimulator  # noqa: E402


def _median_time(f, repeats=7):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lanes", type=int, nargs="+", default=[4, 8, 16])
    args = ap.parse_args()
    N, T = args.runs, args.steps
    print(f"closed loop, {N} runs x {T} steps, 30 policies; times in ms (median of 7)")
    for name in systems.PAPER_SYSTEMS:
        plant = systems.SYSTEMS[name]()
        D, J = plant.n_outputs, plant.n_inputs
        sizes = (D, 8, 2, J)
        rng = np.random.default_rng(0)
        x0 = plant.sample_initial_states(N, rng)
        ey = plant.measurement_noise(rng, N, T)
        eu = 0.5 * rng.standard_normal((N, T - 1, J))
        theta = flatten_layers(mlp_init(sizes, range(30)))
        pidx = rng.integers(0, 30, N)
        ref = FastSimulator(plant, sizes, lanes=1)
        t_ref, out_ref = _median_time(lambda: ref.closed_loop(x0, theta, T, pidx, ey, eu))
        line = f"  {name:16s} one run: {t_ref * 1e3:7.2f}"
        for L in args.lanes:
            sim = FastSimulator(plant, sizes, lanes=L)
            t, out = _median_time(lambda: sim.closed_loop(x0, theta, T, pidx, ey, eu))
            same = all(np.array_equal(a, b) for a, b in zip(out, out_ref))
            line += f" | {L} lanes: {t * 1e3:6.2f} ({t_ref / t:4.1f}x{'' if same else ', DIFFERENT'})"
        print(line)
        scored = FastSimulator(plant, sizes, score=True)
        if scored.score:
            t_cl, _ = _median_time(lambda: scored.closed_loop(x0, theta, T, pidx, ey, eu))
            t_sc, _ = _median_time(lambda: scored.closed_loop_score(x0, theta, T, 0.99, 1.0,
                                                                     pidx, ey, eu))
            print(f"  {'':16s} score rollout {t_sc * 1e3:6.2f} vs closed loop {t_cl * 1e3:6.2f}")
        a1, a8 = AdjointSimulator(plant, sizes, lanes=1), AdjointSimulator(plant, sizes, lanes=8)
        Y, U, X = a1.forward(x0, theta, T, pidx, ey)
        gY, gU = np.ones_like(Y), np.ones_like(U)
        t1, g1 = _median_time(lambda: a1.backward(X, theta, gY, gU, pidx, ey), 3)
        t8, g8 = _median_time(lambda: a8.backward(X, theta, gY, gU, pidx, ey), 3)
        rel = max(float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-300)) for a, b in zip(g1, g8))
        print(f"  {'':16s} adjoint one run {t1 * 1e3:6.2f} | 8 lanes {t8 * 1e3:6.2f} "
              f"({t1 / t8:4.1f}x, max rel. difference {rel:.1e})")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
