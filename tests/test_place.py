"""Tests of multi-input pole placement against python-control and the closed-loop spectrum."""

import control
import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

import koopman_place as kp
from koopman_place.acker import ControllabilityError, acker
from koopman_place.place import (closed_loop_eigenvectors, gain_parameters, place, place_np,
                                 pole_block_form, robust_gain_parameters)


def _poles(rng, K):
    """Distinct conjugate-closed poles inside the unit disc."""
    m = int(rng.integers(0, K // 2 + 1))
    z = rng.uniform(0.2, 0.9, m) * np.exp(1j * rng.uniform(0.1, 3.0, m))
    return np.concatenate([z, np.conj(z), rng.uniform(-0.9, 0.9, K - 2 * m)])


def _pair(rng, K, J):
    A = rng.standard_normal((K, K))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.standard_normal((K, J))


def _matched_error(eigs, poles):
    dist = np.abs(np.asarray(eigs)[:, None] - np.asarray(poles)[None, :])
    rows, cols = linear_sum_assignment(dist)
    return dist[rows, cols].max()


def _eigvec_cond(A, B, F):
    return np.linalg.cond(np.linalg.eig(A - B @ F)[1])


@pytest.mark.parametrize("K,J", [(2, 2), (3, 2), (4, 2), (5, 3), (6, 2), (8, 3)])
def test_places_poles_like_control_place(K, J):
    rng = np.random.default_rng(10 * K + J)
    for _ in range(5):
        A, B = _pair(rng, K, J)
        poles = _poles(rng, K)
        F = place_np(A, B, poles)
        assert F.shape == (J, K)
        assert _matched_error(np.linalg.eigvals(A - B @ F), poles) <= 1e-9
        F_ref = control.place(A, B, poles)
        assert _matched_error(np.linalg.eigvals(A - B @ F_ref), poles) <= 1e-6
        # Robustness: within a small factor of scipy's Tits-Yang (measured
        # worst 2.3x over 200 pairs in benchmarks/bench_place.py).
        assert _eigvec_cond(A, B, F) <= 3 * _eigvec_cond(A, B, F_ref)


@pytest.mark.parametrize("K", range(1, 7))
def test_single_input_equals_acker(K):
    rng = np.random.default_rng(300 + K)
    for _ in range(5):
        A, B = _pair(rng, K, 1)
        poles = _poles(rng, K)
        F = place_np(A, B, poles)
        F_acker = acker(torch.from_numpy(A), torch.from_numpy(B), poles).numpy()
        F_ctrl = np.atleast_2d(control.acker(A, B, poles))
        scale = np.abs(F_acker).max()
        assert np.abs(F - F_acker).max() <= 1e-9 * scale
        assert np.abs(F - F_ctrl).max() <= 1e-9 * scale
        # Any G gives the same single-input gain.
        G = np.random.default_rng(K).standard_normal((1, K))
        assert np.abs(place_np(A, B, poles, G=G) - F_acker).max() <= 1e-8 * scale


@pytest.mark.parametrize("poles", [
    [0.5, 0.5, 0.2, 0.1],                                # multiplicity 2 <= J: diagonal
    [0.3 + 0.2j, 0.3 - 0.2j, 0.3 + 0.2j, 0.3 - 0.2j],    # repeated pair, diagonal
    [0.5, 0.5, 0.5, 0.1],                                # multiplicity 3 > J: Jordan
    [0.4, 0.4, 0.4, 0.4],
])
def test_repeated_poles(poles):
    rng = np.random.default_rng(7)
    A, B = _pair(rng, 4, 2)
    F = place_np(A, B, poles)
    Acl = A - B @ F
    # The characteristic polynomial is exact even where the spectrum of a
    # Jordan block is ill-conditioned.
    assert np.allclose(np.poly(Acl), np.poly(poles), atol=1e-10)
    eigs = np.linalg.eigvals(Acl)
    mult = max(np.sum(np.isclose(poles, p)) for p in poles)
    tol = 1e-9 if mult <= 2 else 1e-4
    assert _matched_error(eigs, poles) <= tol
    if mult <= 2:
        # m <= J: the repeated eigenvalue is non-defective.
        lam = poles[0]
        assert np.linalg.matrix_rank(Acl - lam * np.eye(4), tol=1e-8) == 4 - mult


def test_repeated_pole_beyond_single_input_is_a_jordan_block():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    F = place_np(A, B, [0.8, 0.8])
    np.testing.assert_allclose(F, np.atleast_2d(control.acker(A, B, [0.8, 0.8])), rtol=1e-10)
    np.testing.assert_allclose(pole_block_form([0.8, 0.8], J=1), [[0.8, 1.0], [0.0, 0.8]])
    np.testing.assert_allclose(pole_block_form([0.8, 0.8], J=2), [[0.8, 0.0], [0.0, 0.8]])


def test_uncontrollable_raises_and_safe_masks():
    A = np.diag([0.5, 0.9, 0.3])
    B = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])  # third state unreachable
    with pytest.raises(ControllabilityError, match="cannot be placed"):
        place_np(A, B, [0.1, 0.2, 0.4])
    At = torch.tensor(A, requires_grad=True)
    Bt = torch.tensor(B, requires_grad=True)
    G = torch.ones(2, 3, dtype=torch.float64, requires_grad=True)
    F, cond = place(At, Bt, [0.1, 0.2, 0.4], G=G, safe=True)
    assert torch.equal(F, torch.zeros(2, 3, dtype=torch.float64))
    assert torch.isinf(cond)
    F.sum().backward()
    for t in (At, Bt, G):
        assert torch.equal(t.grad, torch.zeros_like(t))


def test_near_uncontrollable_threshold_and_mixed_batch():
    A = np.diag([0.5, 0.9])
    B_bad = np.array([[1.0, 1.0], [1e-9, 1e-9]])        # rank one in effect
    B_good = np.array([[1.0, 0.0], [0.0, 1.0]])
    poles = [0.1, 0.2]
    with pytest.raises(ControllabilityError, match=r"batch index \(0,\)"):
        place(np.stack([A, A]), np.stack([B_bad, B_good]), poles, G=np.eye(2))
    F, cond = place(np.stack([A, A]), np.stack([B_bad, B_good]), poles, G=np.eye(2), safe=True)
    assert torch.isfinite(F).all() and torch.equal(F[0], torch.zeros(2, 2, dtype=torch.float64))
    assert cond[0] > 1e8 and cond[1] == pytest.approx(1.0)
    eigs = np.linalg.eigvals(A - B_good @ F[1].numpy())
    assert _matched_error(eigs, poles) <= 1e-14
    # A looser max_cond accepts it.
    F, cond = place(A, np.array([[1.0, 0.0], [0.0, 1e-6]]), poles, G=np.eye(2), safe=True,
                    max_cond=1e4)
    assert float(cond) == pytest.approx(1.0) and torch.any(F != 0)


def test_degenerate_G_is_refused():
    rng = np.random.default_rng(3)
    A, B = _pair(rng, 3, 2)
    G = np.ones((2, 3))  # every column of X from the same g: rank deficient for equal poles
    with pytest.raises(ControllabilityError):
        place_np(A, B, [0.2, 0.2, 0.1], G=G)


def test_batched_and_broadcast_shapes_equal_loop():
    rng = np.random.default_rng(11)
    K, J = 4, 2
    A = np.stack([_pair(rng, K, J)[0] for _ in range(3)])          # (3, K, K)
    B = rng.standard_normal((2, 1, K, J))                          # (2, 1, K, J)
    poles = np.stack([_poles(rng, K) for _ in range(3)])           # (3, K)
    F = place(A, B, poles)
    assert F.shape == (2, 3, J, K)
    for i in range(2):
        for j in range(3):
            F_ij = place_np(A[j], B[i, 0], poles[j])
            np.testing.assert_allclose(F[i, j].numpy(), F_ij, rtol=1e-9, atol=1e-12)
    G = robust_gain_parameters(A, B, poles)
    assert G.shape == (2, 3, J, K)
    F_G, cond = place(A, B, poles, G=G, safe=True)
    assert cond.shape == (2, 3)
    np.testing.assert_allclose(F_G.numpy(), F.numpy(), rtol=1e-12, atol=1e-14)
    # One pole set for a batch of models, one model for a batch of G.
    assert place(A, B[0, 0], poles[0]).shape == (3, J, K)
    G1 = torch.randn(5, J, K, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert place(A[0], B[0, 0], poles[0], G=G1).shape == (5, J, K)


def test_gradcheck_in_A_B_G():
    rng = np.random.default_rng(5)
    K, J = 3, 2
    A0, B0 = _pair(rng, K, J)
    poles = [0.3 + 0.4j, 0.3 - 0.4j, -0.2]
    A = torch.tensor(A0, requires_grad=True)
    B = torch.tensor(B0, requires_grad=True)
    G = torch.tensor(rng.standard_normal((J, K)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, g: place(a, b, poles, G=g), (A, B, G))
    assert torch.autograd.gradcheck(lambda a, b, g: place(a, b, poles, G=g, safe=True)[0],
                                    (A, B, G))
    # Batched, with a Jordan block, and the fixed-G gradient of G=None.
    Ab = torch.tensor(np.stack([A0, A0.T]), requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: place(a, B, [0.5, 0.5, 0.5], G=G), (Ab,))
    # With G=None the gradient is taken at the chosen G, held fixed.
    G_star = robust_gain_parameters(A.detach(), B.detach(), poles)
    grads_none = torch.autograd.grad(place(A, B, poles).sum(), (A, B))
    grads_fixed = torch.autograd.grad(place(A, B, poles, G=G_star).sum(), (A, B))
    for a, b in zip(grads_none, grads_fixed):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_gain_parameters_round_trip_and_eigenvectors():
    rng = np.random.default_rng(21)
    for K, J in [(3, 2), (5, 2), (6, 3)]:
        A, B = _pair(rng, K, J)
        poles = _poles(rng, K)
        F_ref = control.place(A, B, poles)
        G = gain_parameters(A, B, F_ref, poles)
        assert G.shape == (J, K)
        F = place_np(A, B, poles, G=G.numpy())
        np.testing.assert_allclose(F, F_ref, rtol=1e-8, atol=1e-10 * np.abs(F_ref).max())
        X, cond = closed_loop_eigenvectors(A, B, poles, G)
        # For distinct poles the normalised cond is that of the unit eigenvectors.
        assert float(cond) == pytest.approx(_eigvec_cond(A, B, F_ref), rel=1e-6)
        Acl = torch.from_numpy(A - B @ F_ref)
        Lam = torch.from_numpy(pole_block_form(poles, J))
        assert torch.allclose(Acl @ X, X @ Lam, atol=1e-10 * float(X.abs().max()))
    # Jordan structure round trip.
    A, B = _pair(rng, 4, 2)
    F = place_np(A, B, [0.5, 0.5, 0.5, 0.1])
    G = gain_parameters(A, B, F, [0.5, 0.5, 0.5, 0.1])
    np.testing.assert_allclose(place_np(A, B, [0.5, 0.5, 0.5, 0.1], G=G.numpy()), F,
                               rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="does not place"):
        gain_parameters(A, B, F, [0.1, 0.2, 0.3, 0.4])


def test_deterministic():
    rng = np.random.default_rng(8)
    A, B = _pair(rng, 5, 2)
    poles = _poles(rng, 5)
    F1 = place_np(A, B, poles)
    F2 = place_np(A, B, poles)
    assert np.array_equal(F1, F2)
    # Same answer inside a batch as alone.
    Fb = place(np.stack([A, A.T]), B, poles)[0].numpy()
    np.testing.assert_allclose(Fb, F1, rtol=1e-12, atol=1e-14)


def test_dtype_and_exports():
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float32)
    B = torch.eye(2, dtype=torch.float32)
    F = place(A, B, [0.5, 0.6])
    assert F.dtype == torch.float32
    assert place([[1, 0], [0, 1]], [[1, 0], [0, 1]], [0.5, 0.6]).dtype == torch.float64
    assert kp.place is place and kp.place_np is place_np


@pytest.mark.parametrize("A,B,poles,G,match", [
    (np.ones((2, 3)), np.ones((2, 1)), [0.1, 0.2], None, "A must be square"),
    (np.eye(2), np.ones((3, 1)), [0.1, 0.2], None, r"B must have shape \(\.\.\., K, J\)"),
    (np.eye(2), np.ones((2, 0)), [0.1, 0.2], None, "at least one column"),
    (np.eye(2), np.ones((2, 2)), [0.1], None, "expected 2 poles"),
    (np.eye(2), np.ones((2, 2)), [0.1j, 0.2], None, "conjugate"),
    (np.eye(2), np.ones((2, 2)), [0.1, 0.2], np.ones((2, 3)), r"G must have shape"),
    (np.eye(2), np.ones((2, 2)), [0.1, 0.2], np.full((2, 2), np.nan), "G must be finite"),
    (np.full((2, 2), np.inf), np.ones((2, 2)), [0.1, 0.2], None, "A must be finite"),
    (np.ones((3, 2, 2)), np.ones((2, 2, 2)), [0.1, 0.2], None, "do not broadcast"),
])
def test_invalid_arguments(A, B, poles, G, match):
    with pytest.raises(ValueError, match=match):
        place(A, B, poles, G=G)


def test_argument_types():
    with pytest.raises(TypeError, match="A must be real"):
        place(np.eye(2) * 1j, np.ones((2, 1)), [0.1, 0.2])
    with pytest.raises(TypeError, match="G must be real"):
        place(np.eye(2), np.ones((2, 1)), [0.1, 0.2], G=[["a", "b"]])
    with pytest.raises(TypeError, match="safe"):
        place(np.eye(2), np.eye(2), [0.1, 0.2], safe=1)
    with pytest.raises(ValueError, match="max_cond"):
        place(np.eye(2), np.eye(2), [0.1, 0.2], max_cond=0.5)
    with pytest.raises(ValueError, match="2-D"):
        place_np(np.ones((1, 2, 2)), np.eye(2), [0.1, 0.2])
