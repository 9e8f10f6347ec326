"""Paper-metric error of the textbook design (linearise at the operating point, ZOH, place).

Run from the repository root: ``python benchmarks/bench_linearize.py [system ...]``.

For each paper system and the six targets ``(|lambda|, arg)`` in (1, 0),
(1, .1), (1, .2), (1, .3), (.96, .2), (.92, .2) (poles ``{lambda, conj
lambda}``, ``{1, 1}`` for arg 0): the operating point the plant gets, and the
mean over 50 deterministic closed-loop runs (``evaluate_policies``, seed
10000) of the eigenvalue error with the paper's nearest matching and with
one-to-one matching, with the fraction of constant and of saturated runs.
No training and no data: the design is a computation, so this is a
measurement of accuracy, not of speed.
"""

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import systems  # noqa: E402
from baselines.linearize import linearization_design  # noqa: E402
from koopman_place.diagnostics import degenerate_runs  # noqa: E402
from koopman_place.engine import closed_loop_runs, evaluate_policies  # noqa: E402
from koopman_place.policies import MLPPolicy  # noqa: E402

TARGETS = [(1.0, 0.0), (1.0, 0.1), (1.0, 0.2), (1.0, 0.3), (0.96, 0.2), (0.92, 0.2)]


def target_poles(mod, arg):
    lam = mod * np.exp(1j * arg)
    return np.array([lam, np.conj(lam)])


def stacked_policy(designs):
    return MLPPolicy([(torch.from_numpy(np.stack([d.W for d in designs])),
                       torch.from_numpy(np.stack([d.b for d in designs])))])


def main(names):
    torch.set_num_threads(1)
    for name in names:
        plant = systems.SYSTEMS[name]()
        poles = np.stack([target_poles(*t) for t in TARGETS])
        designs = [linearization_design(plant, p) for p in poles]
        d0 = designs[0]
        print(f"{name}: rule={d0.rule} x_e={np.round(d0.x_e, 4).tolist()} u_e={d0.u_e.tolist()} "
              f"gain={[d.gain_method for d in designs]}")
        policy = stacked_policy(designs)
        near = evaluate_policies(plant, policy, poles, n_runs=50, seed=10000).mean(1)
        one = evaluate_policies(plant, policy, poles, n_runs=50, seed=10000,
                                matching="one-to-one").mean(1)
        # The same runs again for the diagnostics (same seed, same draws).
        rng = np.random.default_rng(10000)
        x0 = plant.sample_initial_states(50, rng)
        ey = plant.measurement_noise(rng, 50, 200)
        P = len(designs)
        pidx = np.repeat(np.arange(P), 50)
        Y, U, X = closed_loop_runs(plant, policy, np.tile(x0, (P, 1)), 200, pidx,
                                   np.tile(ey, (P, 1, 1)))
        flags = degenerate_runs(plant, Y, U, X)
        const = flags.constant.reshape(P, 50).mean(1)
        sat = flags.saturated.reshape(P, 50).mean(1)
        print("  target          nearest  one-to-one  constant  saturated")
        for t, a, b, c, s in zip(TARGETS, near, one, const, sat):
            print(f"  ({t[0]:.2f}, {t[1]:.1f})   {a:8.3f}  {b:10.3f}  {c:8.2f}  {s:9.2f}")


if __name__ == "__main__":
    main(sys.argv[1:] or list(systems.SYSTEMS))
