"""The compiled Hankel DMD kernel of the training reward (decision D25) against the torch path."""

import numpy as np
import pytest
import torch

import systems
from koopman_place import DesignOptions
from koopman_place._dmd_kernel import MAX_ROWS, supported
from koopman_place.dmd import (_hankel_dmd_eigvals_kernel, _hankel_dmd_eigvals_unsorted,
                               hankel_dmd_eigvals)
from koopman_place.engine import TrainConfig, _errors, evaluate_policies
from koopman_place.nn import mlp_init
from koopman_place.policies import MLPPolicy

pytestmark = pytest.mark.skipif(
    not __import__("koopman_place._compiled", fromlist=["x"]).compiler_available(),
    reason="needs a C compiler")


def _runs(rng, shape, D, T=200):
    """Noisy damped oscillations of random rates, frequencies and phases, ``shape + (T, D)``."""
    t = np.arange(T)
    r = rng.uniform(0.9, 1.0, shape + (1, 1))
    w = rng.uniform(0.05, 0.5, shape + (1, 1))
    ph = rng.uniform(0, 2 * np.pi, shape + (1, D))
    Y = r ** t[:, None] * np.cos(w * t[:, None] + ph) * rng.uniform(0.5, 2, shape + (1, D))
    return Y + 0.01 * rng.standard_normal(Y.shape)


def _same_sets(a, b, tol):
    a, b = np.sort_complex(np.asarray(a).reshape(-1, a.shape[-1])), np.sort_complex(
        np.asarray(b).reshape(-1, b.shape[-1]))
    np.testing.assert_allclose(a, b, rtol=0, atol=tol)


@pytest.mark.parametrize("D, delay, K", [(1, 5, 2), (2, 5, 2), (3, 5, 2), (2, 5, 4), (3, 5, 3),
                                         (4, 8, 2), (2, 3, 6), (3, 10, 2)])
def test_kernel_matches_the_torch_path(D, delay, K):
    rng = np.random.default_rng(D * 100 + delay * 10 + K)
    Y = torch.from_numpy(_runs(rng, (3, 5), D))
    got = _hankel_dmd_eigvals_kernel(Y, delay, K)
    ref = _hankel_dmd_eigvals_unsorted(Y, delay, K)
    assert got.shape == ref.shape == (3, 5, K)
    # The leading pair is signal (agrees to rounding); further ranks fit noise, whose
    # eigenvalues are worse conditioned.
    _same_sets(got, ref, 1e-12 if K == 2 else 1e-8)


def test_kernel_analytic_and_degenerate_runs():
    lam = 0.95 * np.exp(0.2j)
    z = lam ** np.arange(200)
    clean = np.stack([z.real, z.imag], axis=-1)
    Y = np.zeros((4, 200, 2))
    Y[0] = clean
    Y[1] = 3.0                       # constant: rank 1, eigenvalues {1, 0}
    Y[3] = 1e-300 * clean            # tiny: the scale keeps it clear of underflow
    got = _hankel_dmd_eigvals_kernel(torch.from_numpy(Y), 5, 2).numpy()
    _same_sets(got[[0]], np.array([[lam, np.conj(lam)]]), 1e-10)
    _same_sets(got[[1]], np.array([[1.0, 0.0]]), 1e-12)
    np.testing.assert_array_equal(got[2], [0, 0])      # all zero: every direction absent
    _same_sets(got[[3]], np.array([[lam, np.conj(lam)]]), 1e-10)


def test_sizes_beyond_the_kernel_take_the_torch_path_exactly():
    D, delay = 3, 11
    assert D * delay > MAX_ROWS and not supported(D, delay, 2) and supported(2, 5, 2)
    Y = torch.from_numpy(_runs(np.random.default_rng(0), (4,), D))
    assert torch.equal(_hankel_dmd_eigvals_kernel(Y, delay, 2),
                       _hankel_dmd_eigvals_unsorted(Y, delay, 2))
    Y2 = torch.from_numpy(_runs(np.random.default_rng(1), (4,), 2))
    assert torch.equal(_hankel_dmd_eigvals_kernel(Y2, 5, 2, kernel="torch"),
                       _hankel_dmd_eigvals_unsorted(Y2, 5, 2))


def test_reward_and_evaluation_kernels():
    plant = systems.vanderpol()
    rng = np.random.default_rng(3)
    Y = _runs(rng, (12,), 2)
    targets = np.tile(np.array([0.95 * np.exp(0.2j), 0.95 * np.exp(-0.2j)]), (12, 1))
    ref = hankel_dmd_eigvals(Y, 5, 2)
    from koopman_place.dmd import eigenvalue_error
    np.testing.assert_allclose(_errors(Y, targets, 5), eigenvalue_error(targets, ref),
                               rtol=1e-10, atol=1e-14)
    policy = MLPPolicy(mlp_init((2, 8, 1), [0, 1]))
    a = evaluate_policies(plant, policy, targets[0], n_runs=6, seed=5, T=80)
    b = evaluate_policies(plant, policy, targets[0], n_runs=6, seed=5, T=80, dmd="compiled")
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-13)
    with pytest.raises(ValueError, match="dmd"):
        evaluate_policies(plant, policy, targets[0], n_runs=2, T=30, dmd="fast")
    with pytest.raises(ValueError, match="dmd"):
        TrainConfig(dmd="numpy")
    with pytest.raises(ValueError, match="dmd_kernel"):
        DesignOptions(dmd_kernel="fast")
    assert DesignOptions(dmd_kernel="torch").train_config().dmd == "torch"
