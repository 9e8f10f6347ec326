"""Multi-input pole placement: accuracy, robustness and speed of place vs control.place.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_place.py

Prints
- accuracy: max |eig(A - B F) - target| (optimally matched) on seeded random
  pairs with n = 4..8 states and J = 2..3 inputs;
- robustness: condition number of the unit-column eigenvector matrix of
  A - B F, ours over control.place's (scipy's Tits-Yang), median and worst;
- speed: one batched ``place`` call on 1,000 pairs (n = 4, J = 2) against a
  Python loop of ``control.place`` on the same pairs, in the same run, with
  the design-time G search (G=None) and with a given G (the learner's case).
"""

import time

import control
import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from koopman_place.place import place, place_np, robust_gain_parameters

torch.set_num_threads(1)


def random_case(rng, K, J):
    A = rng.standard_normal((K, K))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((K, J))
    # Distinct, conjugate-closed poles inside the unit disc (control.place
    # refuses multiplicities above rank B).
    m = int(rng.integers(0, K // 2 + 1))
    z = rng.uniform(0.2, 0.9, m) * np.exp(1j * rng.uniform(0.1, 3.0, m))
    poles = np.concatenate([z, np.conj(z), rng.uniform(-0.9, 0.9, K - 2 * m)])
    return A, B, poles


def matched_error(eigs, poles):
    dist = np.abs(np.asarray(eigs)[:, None] - np.asarray(poles)[None, :])
    rows, cols = linear_sum_assignment(dist)
    return dist[rows, cols].max()


def eigvec_cond(A, B, F):
    return np.linalg.cond(np.linalg.eig(A - B @ F)[1])


def accuracy_and_robustness(n_per=20, seed=0):
    rng = np.random.default_rng(seed)
    errors, ratios = [], []
    print(f"{'n':>2} {'J':>2} {'pairs':>5} {'max eig err':>12} {'cond ratio median':>18} "
          f"{'worst':>7}")
    for K in range(4, 9):
        for J in (2, 3):
            err, rat = [], []
            for _ in range(n_per):
                A, B, poles = random_case(rng, K, J)
                F = place_np(A, B, poles)
                F_ref = control.place(A, B, poles)
                err.append(matched_error(np.linalg.eigvals(A - B @ F), poles))
                rat.append(eigvec_cond(A, B, F) / eigvec_cond(A, B, F_ref))
            errors += err
            ratios += rat
            print(f"{K:>2} {J:>2} {n_per:>5} {max(err):>12.2e} {np.median(rat):>18.3f} "
                  f"{max(rat):>7.3f}")
    print(f"accuracy: max |eig(A - BF) - target| over {len(errors)} pairs = {max(errors):.2e} "
          f"(goal <= 1e-9)")
    print(f"robustness: cond(X) ours / control.place: median {np.median(ratios):.3f}, "
          f"worst {max(ratios):.3f}, ours better on {np.mean(np.array(ratios) < 1):.0%} "
          f"(goal: worst <= 2)")


def speed(n=1000, seed=1, repeats=3):
    rng = np.random.default_rng(seed)
    cases = [random_case(rng, 4, 2) for _ in range(n)]
    A = torch.from_numpy(np.stack([c[0] for c in cases]))
    B = torch.from_numpy(np.stack([c[1] for c in cases]))
    P = np.stack([c[2] for c in cases])

    def best_of(fn):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    def loop():
        for a, b, p in cases:
            control.place(a, b, p)

    t_ref = best_of(loop)
    t_ours = best_of(lambda: place(A, B, P, safe=True))
    G = robust_gain_parameters(A, B, P)
    t_given = best_of(lambda: place(A, B, P, G=G, safe=True))
    print(f"speed ({n} pairs, n = 4, J = 2, best of {repeats}): control.place loop "
          f"{t_ref * 1e3:.0f} ms; place(G=None) {t_ours * 1e3:.1f} ms -> {t_ref / t_ours:.1f}x; "
          f"place(G given) {t_given * 1e3:.2f} ms -> {t_ref / t_given:.0f}x (goal >= 20x)")


if __name__ == "__main__":
    accuracy_and_robustness()
    speed()
