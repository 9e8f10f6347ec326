"""Tests of Ackermann's formula against python-control and the closed-loop spectrum."""

import control
import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from koopman_place._validation import check_poles, poly_from_poles
from koopman_place.acker import ControllabilityError, acker, acker_np


def _spread_poles(K):
    """K distinct poles inside the unit disc, conjugate pairs plus -0.5 when K is odd."""
    m = K // 2
    z = np.linspace(0.3, 0.8, m) * np.exp(1j * np.linspace(0.4, 2.6, m))
    return np.concatenate([z, np.conj(z), [-0.5] * (K % 2)])


def _controllable_pair(rng, K, max_cond=1e3):
    """Random (A, B) with spectral radius 0.9 and a well-conditioned controllability matrix."""
    while True:
        A = rng.standard_normal((K, K))
        A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
        B = rng.standard_normal((K, 1))
        C = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(K)])
        if np.linalg.cond(C / np.linalg.norm(C, axis=0)) < max_cond:
            return A, B


def _matched_error(eigs, poles):
    dist = np.abs(np.asarray(eigs)[:, None] - np.asarray(poles)[None, :])
    rows, cols = linear_sum_assignment(dist)
    return dist[rows, cols].max()


@pytest.mark.parametrize("K", range(1, 7))
def test_matches_control_acker_and_place(K):
    rng = np.random.default_rng(100 + K)
    poles = _spread_poles(K)
    for _ in range(10):
        A, B = _controllable_pair(rng, K)
        F = acker(torch.from_numpy(A), torch.from_numpy(B), poles).numpy()
        assert F.shape == (1, K)
        F_acker = np.atleast_2d(control.acker(A, B, poles))
        F_place = control.place(A, B, poles)
        scale = np.abs(F_acker).max()
        assert np.abs(F - F_acker).max() <= 1e-9 * scale
        assert np.abs(F - F_place).max() <= 1e-9 * scale


@pytest.mark.parametrize("K", range(1, 11))
def test_closed_loop_eigenvalues_are_the_poles(K):
    # Measured (100 pairs per K, cond < 1e3): <= 3e-11 for K <= 6 and
    # <= 2e-10 for K = 7..10; the bounds leave a margin of 30x or more.
    rng = np.random.default_rng(200 + K)
    poles = _spread_poles(K)
    tol = 1e-9 if K <= 6 else 1e-8
    for _ in range(20):
        A, B = _controllable_pair(rng, K)
        F = acker_np(A, B, poles)
        assert _matched_error(np.linalg.eigvals(A - B @ F), poles) <= tol


def test_repeated_real_pole_pair():
    rng = np.random.default_rng(3)
    A, B = _controllable_pair(rng, 2)
    F = acker_np(A, B, [1.0, 1.0])
    closed = A - B @ F
    # A double pole is defective, so compare the characteristic polynomial.
    np.testing.assert_allclose(np.poly(closed), [1.0, -2.0, 1.0], atol=1e-12)


def test_gradcheck_single_batched_and_safe():
    rng = np.random.default_rng(4)
    A, B = _controllable_pair(rng, 3)
    poles = _spread_poles(3)
    A_t = torch.tensor(A, requires_grad=True)
    B_t = torch.tensor(B, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: acker(a, b, poles), (A_t, B_t))
    assert torch.autograd.gradcheck(lambda a, b: acker(a, b, poles, safe=True)[0], (A_t, B_t))

    pairs = [_controllable_pair(rng, 2) for _ in range(4)]
    A_b = torch.tensor(np.stack([p[0] for p in pairs]), requires_grad=True)
    B_b = torch.tensor(np.stack([p[1] for p in pairs]), requires_grad=True)
    batch_poles = np.stack([[0.9 * np.exp(1j * a), 0.9 * np.exp(-1j * a)]
                            for a in (0.1, 0.2, 0.3, 0.0)])
    assert torch.autograd.gradcheck(lambda a, b: acker(a, b, batch_poles), (A_b, B_b))
    assert torch.autograd.gradcheck(lambda a, b: acker(a, b, batch_poles, safe=True)[0],
                                    (A_b, B_b))


def test_safe_gradient_is_zero_on_masked_entries_only():
    A = torch.tensor(np.stack([np.diag([0.5, 0.9]), [[0.5, 1.0], [0.0, 0.9]]]),
                     requires_grad=True)
    B = torch.tensor([[[1.0], [1e-9]], [[0.0], [1.0]]], requires_grad=True)
    F, cond = acker(A, B, [0.1, 0.2], safe=True)
    F.sum().backward()
    assert cond[0] > 1e8 and cond[1] < 1e3
    assert torch.all(F[0] == 0) and torch.all(A.grad[0] == 0) and torch.all(B.grad[0] == 0)
    assert torch.all(torch.isfinite(A.grad)) and torch.any(A.grad[1] != 0)


def test_batched_equals_loop():
    rng = np.random.default_rng(5)
    pairs = [_controllable_pair(rng, 3) for _ in range(6)]
    A = np.stack([p[0] for p in pairs]).reshape(2, 3, 3, 3)
    B = np.stack([p[1] for p in pairs]).reshape(2, 3, 3, 1)
    angles = np.linspace(0.1, 0.6, 6).reshape(2, 3)
    poles = np.stack([0.8 * np.exp(1j * angles), 0.8 * np.exp(-1j * angles),
                      np.full((2, 3), 0.3)], axis=-1)
    F = acker(A, B, poles).numpy()
    F_shared = acker(A, B, poles[0, 0]).numpy()
    assert F.shape == (2, 3, 1, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(F[i, j], acker_np(A[i, j], B[i, j], poles[i, j]),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(F_shared[i, j], acker_np(A[i, j], B[i, j], poles[0, 0]),
                                       rtol=1e-12, atol=1e-12)
    # One model, many targets: the trainer's case.
    F_targets, cond = acker(A[0, 0], B[0, 0], poles.reshape(6, 3), safe=True)
    assert F_targets.shape == (6, 1, 3) and cond.shape == (6,)
    for k in range(6):
        np.testing.assert_allclose(F_targets[k].numpy(),
                                   acker_np(A[0, 0], B[0, 0], poles.reshape(6, 3)[k]),
                                   rtol=1e-12, atol=1e-12)


def test_float32_in_float32_out():
    rng = np.random.default_rng(6)
    A, B = _controllable_pair(rng, 2)
    F32 = acker(torch.tensor(A, dtype=torch.float32), torch.tensor(B, dtype=torch.float32),
                [0.5, 0.4])
    assert F32.dtype == torch.float32
    F64 = acker(torch.tensor(A, dtype=torch.float32).double(),
                torch.tensor(B, dtype=torch.float32).double(), [0.5, 0.4])
    np.testing.assert_allclose(F32.numpy(), F64.numpy(), rtol=1e-6)
    F_safe, cond = acker(torch.tensor(A, dtype=torch.float32), torch.tensor(B), [0.5, 0.4],
                         safe=True)
    assert F_safe.dtype == torch.float64 and cond.dtype == torch.float64
    assert acker(A.astype(np.float32), B.astype(np.float32), [0.5, 0.4]).dtype == torch.float32
    assert acker(np.eye(1, dtype=int), np.ones((1, 1), dtype=int), [0.5]).dtype == torch.float64


def test_acker_np_matches_control():
    rng = np.random.default_rng(7)
    A, B = _controllable_pair(rng, 4)
    poles = _spread_poles(4)
    F = acker_np(A, B, poles)
    assert isinstance(F, np.ndarray) and F.dtype == np.float64 and F.shape == (1, 4)
    np.testing.assert_allclose(F, np.atleast_2d(control.acker(A, B, poles)), rtol=1e-10)
    np.testing.assert_allclose(acker_np(A.tolist(), B.tolist(), list(poles)), F, rtol=1e-14)
    assert acker_np(np.stack([A, A]), np.stack([B, B]), poles).shape == (2, 1, 4)


@pytest.mark.parametrize("A, B, poles, match", [
    (np.eye(2)[:, :1], np.ones((2, 1)), [0.1, 0.2], "A must be square"),
    (np.eye(2), np.ones(2), [0.1, 0.2], "B must have shape"),
    (np.eye(2), np.ones((3, 1)), [0.1, 0.2], "B must have shape"),
    (np.eye(2), np.ones((2, 2)), [0.1, 0.2], "single-input"),
    (np.eye(2), np.ones((2, 1)), [0.1 + 0.2j, 0.1 + 0.2j], "conjugate"),
    (np.eye(2), np.ones((2, 1)), [0.1, 0.2, 0.3], "expected 2 poles, got 3"),
    (np.eye(2), np.ones((2, 1)), [0.1, np.nan], "poles must be finite"),
    ([[1.0, np.inf], [0.0, 1.0]], np.ones((2, 1)), [0.1, 0.2], "A must be finite"),
    (np.eye(2), [[np.nan], [1.0]], [0.1, 0.2], "B must be finite"),
    (np.zeros((3, 2, 2)), np.ones((2, 2, 1)), [0.1, 0.2], "do not broadcast"),
])
def test_invalid_arguments(A, B, poles, match):
    with pytest.raises(ValueError, match=match):
        acker(A, B, poles)
    with pytest.raises(ValueError, match=match):
        acker_np(A, B, poles)


def test_argument_types():
    with pytest.raises(TypeError, match="A must be real"):
        acker(np.eye(2) * 1j, np.ones((2, 1)), [0.1, 0.2])
    with pytest.raises(TypeError, match="poles"):
        acker(np.eye(2), np.ones((2, 1)), ["a", "b"])
    with pytest.raises(TypeError, match="safe"):
        acker(np.eye(2), np.ones((2, 1)), [0.1, 0.2], safe=1)
    with pytest.raises(ValueError, match="max_cond"):
        acker(np.eye(2), np.ones((2, 1)), [0.1, 0.2], max_cond=0.5)


@pytest.mark.parametrize("A, B", [
    (np.diag([0.5, 0.9]), np.zeros((2, 1))),                  # B = 0
    (np.diag([0.5, 0.9]), np.array([[1.0], [0.0]])),          # rank 1
    (np.diag([0.5, 0.9]), np.array([[1.0], [1e-9]])),         # full rank, cond 2.5e9
    (np.eye(2), np.array([[1.0], [1.0]])),                    # repeated mode
])
def test_uncontrollable_raises_and_safe_masks(A, B):
    with pytest.raises(ControllabilityError, match="controllab"):
        acker(A, B, [0.1, 0.2])
    with pytest.raises(ValueError):
        acker_np(A, B, [0.1, 0.2])
    F, cond = acker(A, B, [0.1, 0.2], safe=True)
    assert torch.all(torch.isfinite(F)) and torch.all(F == 0)
    assert cond.shape == () and cond > 1e8


def test_near_uncontrollable_condition_and_threshold():
    A, B = np.diag([0.5, 0.9]), np.array([[1.0], [1e-9]])
    # The rank test of python-control lets this through, with a huge gain.
    assert np.abs(control.acker(A, B, [0.1, 0.2])).max() > 1e8
    F, cond = acker(A, B, [0.1, 0.2], safe=True, max_cond=np.inf)
    # Column-scaled C = [[1, 1], [1e-9, 1.8e-9]]: cond = 2.5e9 to 1%.
    assert 2.4e9 < float(cond) < 2.6e9
    np.testing.assert_allclose(F.numpy(), np.atleast_2d(control.acker(A, B, [0.1, 0.2])),
                               rtol=1e-6)
    # Raising max_cond accepts it; a singular C is refused whatever max_cond.
    acker(A, B, [0.1, 0.2], max_cond=1e10)
    with pytest.raises(ControllabilityError, match="singular"):
        acker(A, np.zeros((2, 1)), [0.1, 0.2], max_cond=np.inf)


def test_safe_batch_mixed_and_overflow():
    good_A, good_B = _controllable_pair(np.random.default_rng(8), 2)
    A = np.stack([good_A, np.diag([0.5, 0.9]), good_A * 1e200])
    B = np.stack([good_B, np.zeros((2, 1)), good_B * 1e200])
    F, cond = acker(A, B, [0.1, 0.2], safe=True)
    assert torch.all(torch.isfinite(F)) and torch.all(F[1:] == 0)
    np.testing.assert_allclose(F[0].numpy(), acker_np(good_A, good_B, [0.1, 0.2]), rtol=1e-14)
    assert cond[0] < 1e3 and torch.isinf(cond[1]) and torch.isinf(cond[2])
    with pytest.raises(ControllabilityError, match=r"batch index \(1,\)"):
        acker(A[:2], B[:2], [0.1, 0.2])


def test_scale_invariant_condition():
    rng = np.random.default_rng(9)
    A, B = _controllable_pair(rng, 4)
    _, c0 = acker(A, B, _spread_poles(4), safe=True)
    _, c1 = acker(A, B * 1e6, _spread_poles(4), safe=True)
    np.testing.assert_allclose(float(c1), float(c0), rtol=1e-10)


def test_pole_helpers():
    upper = 0.9 + 1e-12 + 0.1j
    p = check_poles([0.5, 0.9 - 0.1j, upper])
    np.testing.assert_array_equal(p, [upper, np.conj(upper), 0.5])
    coeffs = poly_from_poles([[1j, -1j, 2.0], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(coeffs, [[1, -2, 1, -2], [1, -1.5, 0.75, -0.125]], atol=1e-15)
    with pytest.raises(ValueError, match=r"poles\[1\] = 1j has no conjugate partner"):
        check_poles([0.1, 1j])
    with pytest.raises(ValueError, match="expected 3 poles"):
        check_poles([0.1, 0.2], n=3)


def test_pole_pair_fast_path_equals_general_matcher():
    from koopman_place import _validation as v

    values = np.array([0.5, -0.3, 0.0, 1.0, 1.0, 0.2 + 0.4j, 0.2 - 0.4j, 0.2 - 0.4j + 1e-10,
                       0.7j, -0.7j, 0.2 + 0.5j, 0.3 + 1e-12j, 0.3 - 1e-12j, 1e-20j, -1e-20j])
    for a in values:
        for b in values:
            rows = np.array([[a, b]])
            outcomes = []
            for fn in (v._canonical_pole_pairs, v._canonical_pole_rows_general):
                try:
                    outcomes.append(fn(rows, "poles", (1,)))
                except ValueError as exc:
                    outcomes.append(str(exc))
            if isinstance(outcomes[0], str) or isinstance(outcomes[1], str):
                assert outcomes[0] == outcomes[1]
            else:
                np.testing.assert_array_equal(outcomes[0], outcomes[1])


def test_closed_form_2x2_condition_matches_svd():
    rng = np.random.default_rng(10)
    for scale in (1.0, 1e-3, 1e-6, 1e-8):
        A = rng.standard_normal((50, 2, 2))
        B = rng.standard_normal((50, 2, 1))
        B[:, 1] *= scale
        _, cond = acker(A, B, [0.1, 0.2], safe=True, max_cond=np.inf)
        C = np.concatenate([B, A @ B], axis=-1)
        ref = np.linalg.cond(C / np.linalg.norm(C, axis=-2, keepdims=True))
        np.testing.assert_allclose(cond.numpy(), ref, rtol=1e-6)
