"""Timings of the core numerics against their reference implementations.

Run from the repository root: ``python benchmarks/bench_core_math.py``.
Single-threaded torch; medians over repeats; ratios are reference / ours.
"""

import os
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import control  # noqa: E402
from pydmd import HankelDMD  # noqa: E402

from koopman_place.acker import acker  # noqa: E402
from koopman_place.dmd import hankel_dmd_eigvals  # noqa: E402


def _median_time(fn, repeats):
    fn()   # warm-up: lazy initialisation and caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _runs(rng, n_runs, T, D):
    """Noisy damped rotations in the first two features, noise elsewhere."""
    angles = rng.uniform(0.05, 0.35, n_runs)
    radii = rng.uniform(0.95, 1.0, n_runs)
    t = np.arange(T)
    z = (radii[:, None] * np.exp(1j * angles[:, None])) ** t
    Y = 1e-2 * rng.standard_normal((n_runs, T, D))
    Y[..., 0] += z.real
    Y[..., 1] += z.imag
    return Y


def _pydmd_loop(Y, delay, rank):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [HankelDMD(svd_rank=rank, d=delay).fit(y.T).eigs for y in Y]


def _numpy_loop(Y, delay, rank):
    """The straightforward numpy Hankel DMD: one SVD of H1 per run."""
    out = np.empty((Y.shape[0], rank), dtype=complex)
    T, D = Y.shape[1:]
    for i, y in enumerate(Y):
        H = np.lib.stride_tricks.sliding_window_view(y, delay, axis=0)
        H = H.transpose(0, 2, 1).reshape(T - delay + 1, D * delay).T
        H1, H2 = H[:, :-1], H[:, 1:]
        U, s, Vh = np.linalg.svd(H1, full_matrices=False)
        A_hat = U[:, :rank].T @ H2 @ Vh[:rank].T / s[:rank]
        out[i] = np.linalg.eigvals(A_hat)
    return out


def _max_set_difference(a, b):
    return max(np.abs(np.sort_complex(x) - np.sort_complex(y)).max() for x, y in zip(a, b))


def bench_dmd_vs_pydmd(rng):
    Y = _runs(rng, 10, 200, 3)
    t_ref = _median_time(lambda: _pydmd_loop(Y, 5, 2), 11)
    print("hankel_dmd_eigvals, 10 runs (T=200, D=3, delay 5, rank 2)")
    for kernel in ("compiled", "torch"):
        t_ours = _median_time(lambda: hankel_dmd_eigvals(Y, delay=5, rank=2, kernel=kernel), 51)
        diff = _max_set_difference(hankel_dmd_eigvals(Y, 5, 2, kernel=kernel), _pydmd_loop(Y, 5, 2))
        label = "ours (default)" if kernel == "compiled" else "ours, torch path"
        print(f"  {label:16s} kernel={kernel!r:10s} {t_ours * 1e3:8.3f} ms | PyDMD loop "
              f"{t_ref * 1e3:8.3f} ms | speed-up {t_ref / t_ours:6.1f}x (target >= 20x) | "
              f"max |eig diff| {diff:.2e}")


def bench_dmd_hot_path(rng):
    Y = _runs(rng, 600, 200, 2)
    Yt = torch.from_numpy(Y)
    t_ours = _median_time(lambda: hankel_dmd_eigvals(Y, delay=5, rank=2), 15)
    t_torch = _median_time(lambda: hankel_dmd_eigvals(Yt, delay=5, rank=2), 15)
    t_ref = _median_time(lambda: _numpy_loop(Y, 5, 2), 7)
    diff = _max_set_difference(hankel_dmd_eigvals(Y, 5, 2), _numpy_loop(Y, 5, 2))
    print(f"hankel_dmd_eigvals, 600 runs (T=200, D=2, delay 5, rank 2): training hot path")
    print(f"  ours {t_ours * 1e3:8.3f} ms (torch input {t_torch * 1e3:.3f} ms) | numpy SVD loop "
          f"{t_ref * 1e3:8.3f} ms | speed-up {t_ref / t_ours:6.1f}x | max |eig diff| {diff:.2e}")


def bench_dmd_kernel(rng):
    """The training reward's compiled DMD kernel (D25) against the torch path, in the same run."""
    from koopman_place.dmd import _hankel_dmd_eigvals_kernel, _hankel_dmd_eigvals_unsorted
    for D in (2, 3):
        Yt = torch.from_numpy(_runs(rng, 600, 200, D))
        t_kernel = _median_time(lambda: _hankel_dmd_eigvals_kernel(Yt, 5, 2), 15)
        t_torch = _median_time(lambda: _hankel_dmd_eigvals_unsorted(Yt, 5, 2), 15)
        diff = _max_set_difference(_hankel_dmd_eigvals_kernel(Yt, 5, 2).numpy(),
                                   _hankel_dmd_eigvals_unsorted(Yt, 5, 2).numpy())
        print(f"reward DMD, 600 runs (T=200, D={D}, delay 5, rank 2): compiled kernel (D25) vs torch path")
        print(f"  kernel {t_kernel * 1e3:8.3f} ms | torch path {t_torch * 1e3:8.3f} ms | "
              f"speed-up {t_torch / t_kernel:5.2f}x | max |eig diff| {diff:.2e}")


def bench_acker(rng):
    n, K = 1000, 2
    A = rng.standard_normal((n, K, K))
    B = rng.standard_normal((n, K, 1))
    angles = rng.uniform(0.0, 0.3, n)
    lam = 0.95 * np.exp(1j * angles)
    poles = np.stack([lam, np.conj(lam)], axis=-1)
    A_t, B_t = torch.from_numpy(A), torch.from_numpy(B)

    def ours():
        return acker(A_t, B_t, poles, max_cond=np.inf)

    def ours_safe():
        return acker(A_t, B_t, poles, safe=True)

    def reference():
        return np.stack([control.acker(A[i], B[i], poles[i]) for i in range(n)])

    t_ours = _median_time(ours, 51)
    t_safe = _median_time(ours_safe, 51)
    t_ref = _median_time(reference, 5)
    F, F_ref = ours().numpy()[:, 0, :], reference()
    rel = np.abs(F - F_ref).max(axis=-1) / np.abs(F_ref).max(axis=-1)
    print(f"acker, 1000 pairs (K=2), batched vs loop of control.acker")
    print(f"  ours {t_ours * 1e3:8.3f} ms (safe=True {t_safe * 1e3:.3f} ms) | control.acker loop "
          f"{t_ref * 1e3:8.3f} ms | speed-up {t_ref / t_ours:6.1f}x (target >= 50x)")
    print(f"  max |F diff| {np.abs(F - F_ref).max():.2e}, max relative {rel.max():.2e}")


def main():
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, numpy {np.__version__}, control {control.__version__}, "
          f"torch threads {torch.get_num_threads()}")
    rng = np.random.default_rng(0)
    bench_dmd_vs_pydmd(rng)
    bench_dmd_hot_path(rng)
    bench_dmd_kernel(rng)
    bench_acker(rng)


if __name__ == "__main__":
    main()
