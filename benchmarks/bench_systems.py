"""Cost of one batched CVODES step against a per-run solve_ivp loop, in one process.

Run from the repository root: ``python benchmarks/bench_systems.py``.

For each system of ``systems.SYSTEMS`` (the two-input plant too) and
N = 10, 100 runs: the time of one call of ``ControlSystem.step`` (CVODES
through casadi.integrator, mapped over the runs, tolerance 1e-12) and of a
Python loop of ``scipy.integrate.solve_ivp`` over the runs at the same
tolerance (DOP853) and at a loose one (RK45, 1e-8), in microseconds per
run-step, with the compiled fixed-step path of the training engine for
reference. Medians over repeats.
"""

import os
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from koopman_place.simulator import fast_simulator  # noqa: E402


def _median(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _solve_ivp_loop(plant, x, u, method, tol):
    f = plant.rhs_function()
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        ui = u[i]
        sol = solve_ivp(lambda _, xx: np.asarray(f(xx, ui)).ravel(), (0.0, plant.dt), x[i],
                        method=method, rtol=tol, atol=tol)
        out[i] = plant.clip_state(sol.y[:, -1])
    return out


def main():
    print("us per run-step (median); CVODES = ControlSystem.step, one mapped call for all runs")
    print(f"{'system':20s} {'N':>4s} {'CVODES 1e-12':>13s} {'solve_ivp DOP853 1e-12':>23s} "
          f"{'ratio':>6s} {'solve_ivp RK45 1e-8':>20s} {'compiled RK4':>13s}")
    for name, make in systems.SYSTEMS.items():
        plant = make()
        sim = fast_simulator(plant)
        for N in (10, 100):
            rng = np.random.default_rng(0)
            # States on the system's own trajectories, controls at random in the bound.
            x = plant.sample_initial_states(N, rng)
            for _ in range(20):
                x = plant.step(x, rng.uniform(*plant.input_bounds, size=(N, plant.n_inputs)))
            u = rng.uniform(*plant.input_bounds, size=(N, plant.n_inputs))
            reps = 20 if N == 10 else 5
            t_cv = _median(lambda: plant.step(x, u), reps) / N
            t_ref = _median(lambda: _solve_ivp_loop(plant, x, u, "DOP853", 1e-12), 3) / N
            t_loose = _median(lambda: _solve_ivp_loop(plant, x, u, "RK45", 1e-8), 3) / N
            t_rk4 = _median(lambda: sim.step(x, u), 50) / N
            print(f"{name:20s} {N:4d} {t_cv * 1e6:13.1f} {t_ref * 1e6:23.1f} {t_ref / t_cv:6.1f} "
                  f"{t_loose * 1e6:20.1f} {t_rk4 * 1e6:13.2f}")


if __name__ == "__main__":
    main()
