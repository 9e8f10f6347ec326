"""Tests of Hankel DMD eigenvalues against PyDMD and analytic spectra, and of the reward."""

import warnings

import numpy as np
import pytest
import torch

import systems
from koopman_place.dmd import eigenvalue_error, hankel_dmd_eigvals

TARGETS = [1.0, np.exp(0.1j), np.exp(0.2j), np.exp(0.3j), 0.96 * np.exp(0.2j),
           0.92 * np.exp(0.2j)]


def _pydmd_eigs(y, delay, rank):
    """PyDMD's Hankel DMD eigenvalues of one run y (T, D).

    PyDMD wants snapshots as columns, hence ``y.T``. Its pseudo-Hankel matrix
    stacks ``d`` consecutive snapshots time-major, ``(D d, T - d + 1)``, and
    the wrapped DMD takes X = H[:, :-1], Y = H[:, 1:] -- the H1, H2 of
    SPEC.md. With the defaults (no TLSQ, no rescaling, no forward-backward)
    its operator is ``U^T Y V S^{-1}`` for the rank-``svd_rank`` SVD of X,
    ours. ``exact`` only changes the modes, not the eigenvalues, so the
    default ``exact=False`` is as good as any.
    """
    from pydmd import HankelDMD

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return HankelDMD(svd_rank=rank, d=delay).fit(y.T).eigs


def _rotation(lam, T=200):
    z = lam ** np.arange(T)
    return np.stack([z.real, z.imag], axis=-1)


def _assert_matches_pydmd(Y, delay, rank, tol=1e-8):
    ours = hankel_dmd_eigvals(Y, delay=delay, rank=rank)
    for i in range(Y.shape[0]):
        ref = _pydmd_eigs(Y[i], delay, rank)
        np.testing.assert_allclose(np.sort_complex(ours[i]), np.sort_complex(ref),
                                   rtol=0, atol=tol)


@pytest.mark.parametrize("lam", TARGETS[1:])
def test_matches_pydmd_on_clean_rotations(lam):
    _assert_matches_pydmd(_rotation(lam)[None], delay=5, rank=2)


def test_matches_pydmd_on_constant_run_dominant_eigenvalue():
    # lambda = 1 rotates nothing: the run is constant, its Hankel matrix has
    # rank 1, and PyDMD's second eigenvalue comes from dividing rounding
    # errors. Only the eigenvalue 1 is defined; ours sets the other to 0.
    Y = _rotation(1.0 + 0j)
    ours = hankel_dmd_eigvals(Y, delay=5, rank=2)
    ref = _pydmd_eigs(Y, 5, 2)
    dominant = ref[np.argmin(np.abs(ref - 1.0))]
    assert abs(ours[0] - dominant) <= 1e-8 and abs(ours[0] - 1.0) <= 1e-12
    assert ours[1] == 0


@pytest.mark.parametrize("lam", TARGETS)
def test_matches_pydmd_on_noisy_rotations(lam):
    rng = np.random.default_rng(1)
    Y = _rotation(lam)[None] + 1e-2 * rng.standard_normal((4, 200, 2))
    _assert_matches_pydmd(Y, delay=5, rank=2)
    _assert_matches_pydmd(Y, delay=3, rank=4)


@pytest.mark.parametrize("make", [systems.vanderpol, systems.fitzhugh_nagumo, systems.duffing,
                                  systems.rossler])
def test_matches_pydmd_on_paper_systems(make):
    Y, _ = make().random_control_data(n_sequences=3, T=200, seed=0)
    assert Y.shape[-1] == (3 if make is systems.rossler else 2)
    _assert_matches_pydmd(Y, delay=5, rank=2)
    _assert_matches_pydmd(Y, delay=5, rank=3)


@pytest.mark.parametrize("lam", TARGETS[1:])
def test_recovers_analytic_eigenvalues_noise_free(lam):
    target = np.array([lam, np.conj(lam)])
    rotation = hankel_dmd_eigvals(_rotation(lam), delay=5, rank=2)
    # The first feature alone: y_t = |lambda|^t cos(t arg lambda), D = 1.
    cosine = hankel_dmd_eigvals(_rotation(lam)[:, :1], delay=5, rank=2)
    np.testing.assert_allclose(rotation, target, atol=1e-6)
    np.testing.assert_allclose(cosine, target, atol=1e-6)


@pytest.mark.parametrize("lam", TARGETS[1:])
def test_recovers_analytic_eigenvalues_at_noise_1e_2(lam):
    # Largest error over 20 seeds, T = 200 (measured): |lambda| = 1: 1.2e-4
    # for the rotation, 8.6e-4 for the cosine; |lambda| = 0.96 and 0.92 the
    # signal decays into the noise: 1.2e-3 and 2.6e-3 (rotation), 4.7e-3
    # and 1.3e-2 (cosine). Tolerances are about twice those.
    undamped = abs(abs(lam) - 1) < 1e-12
    tol_rotation, tol_cosine = (3e-4, 2e-3) if undamped else (6e-3, 3e-2)
    target = np.sort_complex(np.array([lam, np.conj(lam)]))
    clean = _rotation(lam)
    for seed in range(10):
        rng = np.random.default_rng(seed)
        noisy = clean + 1e-2 * rng.standard_normal(clean.shape)
        rotation = hankel_dmd_eigvals(noisy, delay=5, rank=2)
        cosine = hankel_dmd_eigvals(noisy[:, :1], delay=5, rank=2)
        assert np.abs(np.sort_complex(rotation) - target).max() <= tol_rotation
        assert np.abs(np.sort_complex(cosine) - target).max() <= tol_cosine


@pytest.mark.parametrize("kernel", ["compiled", "torch"])
def test_sort_order(kernel):
    lam = hankel_dmd_eigvals(_rotation(0.9 * np.exp(0.3j)), delay=5, rank=2, kernel=kernel)
    assert lam[0].imag > 0 and lam[1] == np.conj(lam[0])
    # Real eigenvalues of equal modulus: descending real part, although each kernel's
    # rounding leaves the two moduli apart by about 1e-14 (in opposite directions).
    t = np.arange(40)
    y = (0.5 ** t + (-0.5) ** t + 0.8 ** t)[:, None]
    lam = hankel_dmd_eigvals(y, delay=5, rank=3, kernel=kernel)
    np.testing.assert_allclose(lam, [0.8, 0.5, -0.5], atol=1e-10)
    assert np.all(lam.imag == 0)


def test_compiled_kernel_equals_torch_path_and_kernel_is_checked():
    rng = np.random.default_rng(4)
    Y = np.stack([_rotation(lam) for lam in TARGETS]) + 1e-2 * rng.standard_normal((6, 200, 2))
    # Rank 4 takes two eigenvalues of noise-level singular values, which the Gram matrix of both
    # paths resolves to about eps (s_1 / s_r)^2 only.
    for delay, rank, tol in ((5, 2, 1e-12), (3, 4, 1e-9)):
        np.testing.assert_allclose(hankel_dmd_eigvals(Y, delay, rank),
                                   hankel_dmd_eigvals(Y, delay, rank, kernel="torch"),
                                   rtol=0, atol=tol)
    # Beyond the kernel's size (D * delay > 32) the compiled choice is the torch path itself.
    Z = rng.standard_normal((2, 100, 4))
    np.testing.assert_array_equal(hankel_dmd_eigvals(Z, 9, 2),
                                  hankel_dmd_eigvals(Z, 9, 2, kernel="torch"))
    for bad in ("numpy", None, 1):
        with pytest.raises(ValueError, match="kernel must be one of"):
            hankel_dmd_eigvals(Y, 5, 2, kernel=bad)


def test_batched_equals_loop_and_torch_equals_numpy():
    rng = np.random.default_rng(2)
    Y = np.stack([_rotation(lam) for lam in TARGETS]) + 1e-2 * rng.standard_normal((6, 200, 2))
    Y = Y.reshape(2, 3, 200, 2)
    lam = hankel_dmd_eigvals(Y, delay=5, rank=2)
    assert isinstance(lam, np.ndarray) and lam.dtype == np.complex128 and lam.shape == (2, 3, 2)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(lam[i, j], hankel_dmd_eigvals(Y[i, j], 5, 2),
                                       rtol=0, atol=1e-13)
    Yt = torch.tensor(Y, requires_grad=True)
    lam_t = hankel_dmd_eigvals(Yt, delay=5, rank=2)
    assert isinstance(lam_t, torch.Tensor) and lam_t.dtype == torch.complex128
    np.testing.assert_array_equal(lam_t.numpy(), lam)
    lam_32 = hankel_dmd_eigvals(Yt.detach().float(), delay=5, rank=2)
    assert lam_32.dtype == torch.complex128
    np.testing.assert_allclose(lam_32.numpy(), lam, atol=1e-5)
    np.testing.assert_allclose(hankel_dmd_eigvals(Y[0, 0].tolist()), lam[0, 0], atol=1e-15)
    # A non-contiguous view gives the same as a copy.
    Yw = np.ascontiguousarray(Y[0].swapaxes(-1, -2)).swapaxes(-1, -2)
    np.testing.assert_array_equal(hankel_dmd_eigvals(Yw), lam[0])


def test_degenerate_sequences():
    zeros = hankel_dmd_eigvals(np.zeros((2, 50, 3)), delay=5, rank=4)
    np.testing.assert_array_equal(zeros, np.zeros((2, 4)))
    for value in ([1.0, 0.0], [3.7, -2.1], [-90.0, 12.0], [1e-300, 1e-300]):
        constant = np.broadcast_to(value, (200, 2))
        lam = hankel_dmd_eigvals(constant, delay=5, rank=2)
        assert np.all(np.isfinite(lam))
        np.testing.assert_allclose(lam, [1.0, 0.0], atol=1e-12)
        assert lam[1] == 0
    # Exact rank 2 asked for rank 4: the two null directions give 0.
    lam = hankel_dmd_eigvals(_rotation(np.exp(0.2j)), delay=5, rank=4)
    np.testing.assert_allclose(lam, [np.exp(0.2j), np.exp(-0.2j), 0, 0], atol=1e-10)
    assert hankel_dmd_eigvals(np.zeros((0, 50, 2))).shape == (0, 2)


def test_minimal_lengths():
    rng = np.random.default_rng(3)
    y = rng.standard_normal((8, 2))
    lam = hankel_dmd_eigvals(y, delay=5, rank=3)      # T - delay = 3 columns
    ref = _pydmd_eigs(y, 5, 3)
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(ref), atol=1e-8)


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(Y=np.zeros((5, 2)), delay=5), ValueError, "T > delay"),
    (dict(Y=np.zeros((50, 2)), rank=11), ValueError, "rank = 11 exceeds"),
    (dict(Y=np.zeros((8, 2)), delay=5, rank=4), ValueError, "rank = 4 exceeds"),
    (dict(Y=np.zeros(50)), ValueError, r"\(\.\.\., T, D\)"),
    (dict(Y=np.full((50, 2), np.nan)), ValueError, "Y must be finite"),
    (dict(Y=np.zeros((50, 2)), delay=0), ValueError, "delay must be positive"),
    (dict(Y=np.zeros((50, 2)), rank=-1), ValueError, "rank must be positive"),
    (dict(Y=np.zeros((50, 2)), delay=2.0), TypeError, "delay must be an int"),
    (dict(Y=np.zeros((50, 2)), rank=True), TypeError, "rank must be an int"),
    (dict(Y=np.zeros((50, 2), dtype=complex)), TypeError, "Y must be real"),
    (dict(Y=[["a", "b"]] * 10), TypeError, "Y must be real numeric"),
])
def test_invalid_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        hankel_dmd_eigvals(**kwargs)


def test_eigenvalue_error_hand_computed():
    pair = [0.6 + 0.8j, 0.6 - 0.8j]
    assert eigenvalue_error(pair, pair) == 0
    # Each target finds its nearest estimate: 0 and |0.6-0.8j - (0.6+0.8j)| = 1.6.
    np.testing.assert_allclose(eigenvalue_error(pair, [0.6 + 0.8j, 5.0]), 0.8)
    # K' = 1 (one estimate for both targets): distances 0.8 and 0.8.
    np.testing.assert_allclose(eigenvalue_error(pair, [0.6]), 0.8)
    # K' = 3 > K: the extra estimate is ignored; {1, 1} vs {1, 0}: 0.
    np.testing.assert_allclose(eigenvalue_error([1, 1], [0.0, 1.0, -3.0]), 0.0)
    np.testing.assert_allclose(eigenvalue_error([1, 1], [0.0, 0.5]), 0.5)
    # Batched estimates, one target set; then batched targets too.
    est = np.array([[0.6 + 0.8j, 0.6 - 0.8j], [0.6 + 0.7j, 0.6 - 0.7j], [0, 0]])
    err = eigenvalue_error(pair, est)
    assert err.shape == (3,) and err.dtype == np.float64
    np.testing.assert_allclose(err, [0.0, 0.1, 1.0])
    targets = np.array([pair, [0.5, 0.5], [0, 0]])
    np.testing.assert_allclose(eigenvalue_error(targets, est), [0.0, np.hypot(0.1, 0.7), 0.0])
    err_t = eigenvalue_error(torch.tensor(targets), torch.tensor(est))
    assert isinstance(err_t, torch.Tensor) and err_t.dtype == torch.float64
    np.testing.assert_allclose(err_t.numpy(), eigenvalue_error(targets, est), rtol=1e-15)
    # Broadcast leading dims: (2, 1, K) against (3, K').
    assert eigenvalue_error(targets[:2, None], est).shape == (2, 3)


def test_eigenvalue_error_invalid():
    with pytest.raises(ValueError, match="target must hold"):
        eigenvalue_error([], [1.0])
    with pytest.raises(ValueError, match="estimated must be finite"):
        eigenvalue_error([1.0], [np.nan])
    with pytest.raises(ValueError, match="do not broadcast"):
        eigenvalue_error(np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(TypeError, match="estimated"):
        eigenvalue_error([1.0], ["x"])


def test_reward_of_dmd_on_rotation_is_small():
    lam = 0.96 * np.exp(0.2j)
    err = eigenvalue_error([lam, np.conj(lam)], hankel_dmd_eigvals(_rotation(lam)))
    assert 0 <= err <= 1e-12
