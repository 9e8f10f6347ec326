"""The Koopman autoencoder (SN) fit: its loss, its solvers, batching, seeding and config checks."""

import numpy as np
import pytest
import torch

from koopman_place._sn_solvers import (_FlatAdam, _losses, _point_major, _segments,
                                      _sequence_losses, _SNGradient, _SNSequenceLoss,
                                      _theta_layout, _to_theta, _window_arrays, _windows)
from koopman_place.identification import AutoencoderConfig, fit_koopman_autoencoder
from koopman_place._sn_kernel import CompiledSNEpoch, CompiledSNValue, sn_kernel
from koopman_place.nn import mlp_init
from koopman_place.optim import BatchedAdam

SOLVERS = ["segments", "bfgs", "adam", "adam-autograd"]
SMALL = dict(max_epochs=6, max_steps=12, batch_segments=4, segment_windows=5, batch_size=16)


def _koopman_linear_data(N=12, T=30, seed=0):
    """Measurements y = C g of a latent linear system g+ = A g + B u: exactly Koopman-linear."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.95, 0.2], [-0.2, 0.95]])
    B = np.array([[0.0], [0.3]])
    C = np.array([[1.0, 0.5], [-0.3, 1.2]])
    U = rng.uniform(-1, 1, (N, T - 1, 1))
    g = np.zeros((N, T, 2))
    g[:, 0] = rng.uniform(-1, 1, (N, 2))
    for t in range(T - 1):
        g[:, t + 1] = g[:, t] @ A.T + U[:, t] @ B.T
    return g @ C.T, U, A


def _random_model(D=2, K=2, J=1, P=2, seed=0):
    psi = mlp_init((D, 8, K), range(seed, seed + P))
    dec = mlp_init((K, 8, D), range(seed + 10, seed + 10 + P))
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(P, K, K, generator=g, dtype=torch.float64) * 0.5
    B = torch.randn(P, K, J, generator=g, dtype=torch.float64)
    return psi, dec, A, B


@pytest.mark.parametrize("weights", [(1.0, 1.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
                                     (0.3, 2.0, 0.7)])
def test_fused_sequence_loss_equals_the_loss_of_all_windows(weights):
    rng = np.random.default_rng(1)
    Y = torch.from_numpy(rng.standard_normal((2, 3, 17, 2)))
    U = torch.from_numpy(rng.standard_normal((2, 3, 16, 1)))
    psi, dec, A, B = _random_model()
    with torch.no_grad():
        ref = _losses(psi, dec, A, B, *_windows(Y, U, 4), weights)
        ours = _sequence_losses(psi, dec, A, B, Y, U, 4, weights)
    np.testing.assert_allclose(ours.numpy(), ref.numpy(), rtol=1e-12)


def test_fused_loss_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    Y = torch.from_numpy(rng.standard_normal((1, 2, 12, 2)))
    U = torch.from_numpy(rng.standard_normal((1, 2, 11, 1)))
    psi, dec, A, B = _random_model(P=1)
    A.requires_grad_(True)
    _sequence_losses(psi, dec, A, B, Y, U, 3, (1.0, 1.0, 1.0)).sum().backward()
    h = 1e-6
    fd = np.zeros((2, 2))
    with torch.no_grad():
        for i in range(2):
            for j in range(2):
                E = torch.zeros_like(A)
                E[0, i, j] = h
                fd[i, j] = (_sequence_losses(psi, dec, A + E, B, Y, U, 3, (1.0, 1.0, 1.0))
                            - _sequence_losses(psi, dec, A - E, B, Y, U, 3, (1.0, 1.0, 1.0))).item() / (2 * h)
    np.testing.assert_allclose(A.grad[0].numpy(), fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("b", [4, 5, 13, 100])
def test_segments_hold_every_window(b):
    rng = np.random.default_rng(3)
    L, T = 4, 17
    Y = torch.from_numpy(rng.standard_normal((2, 3, T, 2)))
    U = torch.from_numpy(rng.standard_normal((2, 3, T - 1, 1)))
    ys, us = _segments(Y, U, L, b)
    yw, uw = _windows(Y, U, L)
    ysw, usw = _windows(ys, us, L)
    for p in range(2):
        ours = {tuple(np.round(w.numpy().ravel(), 12)) for w in ysw[p]}
        ref = {tuple(np.round(w.numpy().ravel(), 12)) for w in yw[p]}
        assert ours == ref
    assert ys.shape[2] == min(b, T - L) + L and us.shape[2] == ys.shape[2] - 1


@pytest.mark.parametrize("solver", SOLVERS)
def test_fit_recovers_a_koopman_linear_system(solver):
    Y, U, A = _koopman_linear_data()
    budget = {"segments": dict(max_epochs=1500, max_steps=1500), "bfgs": dict(max_epochs=150),
              "adam": dict(max_epochs=150, lr=1e-2), "adam-autograd": dict(max_epochs=150, lr=1e-2)}[solver]
    cfg = AutoencoderConfig(solver=solver, patience=10_000, tol=0.0, **budget)
    fit = fit_koopman_autoencoder(Y, U, seeds=[0], config=cfg)
    h = fit.history["validation_loss"][0]
    assert fit.validation_loss[0] < h[0] / 20
    # The latent matrix is only defined up to a similarity: compare eigenvalues.
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(fit.A[0].numpy())),
                               np.sort_complex(np.linalg.eigvals(A)), atol=0.05)


@pytest.mark.parametrize("solver", SOLVERS)
def test_same_seed_same_fit(solver):
    Y, U, _ = _koopman_linear_data()
    cfg = AutoencoderConfig(solver=solver, **SMALL)
    a = fit_koopman_autoencoder(Y, U, [4], cfg)
    b = fit_koopman_autoencoder(Y, U, [4], cfg)
    c = fit_koopman_autoencoder(Y, U, [5], cfg)
    for x, y in zip(a.psi_layers + a.decoder_layers, b.psi_layers + b.decoder_layers):
        assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])
    assert torch.equal(a.A, b.A) and torch.equal(a.B, b.B)
    assert not torch.equal(a.A, c.A)


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_fit_does_not_depend_on_its_batch_mates(solver):
    Y, U, _ = _koopman_linear_data()
    rng = np.random.default_rng(9)
    Ys = np.stack([Y, Y + 0.1 * rng.standard_normal(Y.shape), Y[::-1].copy()])
    Us = np.stack([U, U, U[::-1].copy()])
    cfg = AutoencoderConfig(solver=solver, **SMALL)
    many = fit_koopman_autoencoder(Ys, Us, [3, 8, 1], cfg)
    for j, seed in enumerate([3, 8, 1]):
        one = fit_koopman_autoencoder(Ys[j:j + 1], Us[j:j + 1], [seed], cfg)
        got = many.select([j])
        for x, y in zip(one.psi_layers + one.decoder_layers, got.psi_layers + got.decoder_layers):
            np.testing.assert_allclose(x[0].numpy(), y[0].numpy(), rtol=0, atol=1e-10)
            np.testing.assert_allclose(x[1].numpy(), y[1].numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(one.A.numpy(), got.A.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(one.B.numpy(), got.B.numpy(), rtol=0, atol=1e-10)
        assert one.best_epoch[0] == got.best_epoch[0]
        np.testing.assert_allclose(one.validation_loss, got.validation_loss, rtol=1e-10)


def test_early_stop_triggers_and_keeps_the_best_parameters():
    Y, U, _ = _koopman_linear_data()
    cfg = AutoencoderConfig(solver="segments", max_epochs=200, max_steps=100_000, patience=5, tol=0.5)
    fit = fit_koopman_autoencoder(Y, U, [0], cfg)
    n = fit.history["validation_loss"].shape[1]
    assert n < 200
    assert fit.validation_loss[0] == np.nanmin(fit.history["validation_loss"][0])


@pytest.mark.parametrize("field, value, exc", [
    ("batch_size", 0, ValueError), ("horizon", 0, ValueError), ("hidden", 0, ValueError),
    ("max_epochs", 0, ValueError), ("K", -1, ValueError), ("patience", 0, ValueError),
    ("max_steps", 0, ValueError), ("batch_segments", 0, ValueError),
    ("segment_windows", 0, ValueError), ("hidden", 2.5, TypeError), ("batch_size", True, TypeError),
    ("weights", (1.0, 1.0), ValueError), ("weights", (1.0, -1.0, 1.0), ValueError),
    ("weights", (0.0, 0.0, 0.0), ValueError), ("weights", 3.0, TypeError),
    ("weights", ("a", 1, 1), TypeError), ("lr", "fast", TypeError), ("lr", 0.0, ValueError),
    ("lr", float("nan"), ValueError), ("tol", -1.0, ValueError),
    ("validation_fraction", 1.0, ValueError), ("solver", "sgd", ValueError),
    ("kernel", "cuda", ValueError),
])
def test_bad_config_values_name_the_field(field, value, exc):
    with pytest.raises(exc, match=field):
        AutoencoderConfig(**{field: value})


def test_config_resolves_the_solver_step_size():
    assert AutoencoderConfig().resolved_lr == 1e-3
    assert AutoencoderConfig(solver="segments").resolved_lr == 1e-2
    assert AutoencoderConfig(lr=3e-3).resolved_lr == 3e-3
    assert AutoencoderConfig(weights=[1, 2, 3]).weights == (1.0, 2.0, 3.0)
    with pytest.raises(TypeError, match="config"):
        fit_koopman_autoencoder(np.zeros((3, 10, 2)), np.zeros((3, 9, 1)), [0], config={"K": 2})


def _model_params(D, K, J, H, seed):
    psi = mlp_init((D, H, K), [seed])
    dec = mlp_init((K, H, D), [seed + 1])
    g = torch.Generator().manual_seed(seed)
    A = (0.5 * torch.randn(1, K, K, generator=g, dtype=torch.float64)).requires_grad_(True)
    B = torch.randn(1, K, J, generator=g, dtype=torch.float64).requires_grad_(True)
    return [t for layer in psi + dec for t in layer] + [A, B]


@pytest.mark.parametrize("D, K, J, H, L, weights", [
    (2, 2, 1, 8, 4, (1.0, 1.0, 1.0)), (3, 2, 2, 5, 3, (0.3, 2.0, 0.7)), (2, 3, 1, 8, 1, (1.0, 0.0, 0.0)),
    (1, 2, 1, 4, 2, (0.0, 1.0, 0.0)), (2, 2, 1, 8, 4, (0.0, 0.0, 1.0)),
])
def test_hand_written_loss_and_gradient_equal_autograd(D, K, J, H, L, weights):
    rng = np.random.default_rng(D + 10 * K + 100 * L)
    Y, U = rng.standard_normal((3, 12, D)), rng.uniform(-1, 1, (3, 11, J))
    params = _model_params(D, K, J, H, seed=L)
    psi, dec = [tuple(params[0:2]), tuple(params[2:4])], [tuple(params[4:6]), tuple(params[6:8])]
    yw, uw = _windows(torch.from_numpy(Y[None]), torch.from_numpy(U[None]), L)
    ref = _losses(psi, dec, params[8], params[9], yw, uw, weights)
    ref.sum().backward()
    ref_grad = _to_theta([p.grad for p in params], D, K, J, H)
    theta = _to_theta(params, D, K, J, H)
    grad = np.full_like(theta, np.nan)
    X, Uw = _window_arrays(Y, U, L)
    X, Uw = _point_major(X[None], Uw[None])
    f = _SNGradient(yw.shape[1], D, K, J, H, L, weights, theta, grad)
    loss = f(X[0], Uw[0], torch.from_numpy(X[0]))
    np.testing.assert_allclose(loss, ref.item(), rtol=1e-12)
    np.testing.assert_allclose(grad, ref_grad, rtol=0, atol=1e-12 * np.abs(ref_grad).max())
    # The forward-only instance and the held-out loss of whole sequences give the same number.
    f_val = _SNGradient(yw.shape[1], D, K, J, H, L, weights, theta)
    assert f_val(X[0], Uw[0], torch.from_numpy(X[0]), grad=False) == loss
    np.testing.assert_allclose(_SNSequenceLoss(Y, U, L, weights, theta, D, K, J, H)(), ref.item(), rtol=1e-12)
    # The compiled kernel (D20), on every window and on a partial group of windows in another order.
    lib = sn_kernel(D, K, J, H, L, weights)
    if lib is None:
        pytest.skip("no C compiler")
    kern = CompiledSNEpoch(lib, Y, U, theta[0], [1.0], [1.0])
    c_loss, c_grad = kern.loss_and_grad(np.arange(yw.shape[1]))
    np.testing.assert_allclose(c_loss, ref.item(), rtol=1e-12)
    np.testing.assert_allclose(c_grad, ref_grad[0], rtol=0, atol=1e-12 * np.abs(ref_grad).max())
    sub = np.random.default_rng(0).permutation(yw.shape[1])[:11]
    ref_sub = _losses(psi, dec, params[8], params[9], yw[:, sub], uw[:, sub], weights)
    np.testing.assert_allclose(kern.loss_and_grad(sub)[0], ref_sub.item(), rtol=1e-12)
    # The compiled held-out loss (forward pass only) reads theta at each call.
    value = CompiledSNValue(lib, Y, U, theta[0], L)
    np.testing.assert_allclose(value(), ref.item(), rtol=1e-12)
    theta *= 1.1
    np.testing.assert_allclose(value(), _SNSequenceLoss(Y, U, L, weights, theta, D, K, J, H)(),
                               rtol=1e-12)
    assert value() != c_loss


def test_flat_adam_equals_batched_adam_to_the_bit():
    rng = np.random.default_rng(4)
    p = torch.from_numpy(rng.standard_normal((1, 7))).requires_grad_(True)
    ref = BatchedAdam([p], lr=1e-2)
    theta = p.detach().numpy().copy()
    ours = _FlatAdam(theta, 1e-2, n_table=2000)
    for _ in range(2500):
        g = rng.standard_normal((1, 7))
        p.grad = torch.from_numpy(g.copy())
        ref.step(torch.ones(1, dtype=torch.bool))
        ours.step(g)
    assert np.array_equal(theta, p.detach().numpy())


def test_adam_equals_the_autograd_adam_on_a_short_fit():
    import systems
    Y, U = systems.vanderpol().random_control_data(20, 60, seed=1)
    fits = [fit_koopman_autoencoder(Y, U, [2, 5], AutoencoderConfig(solver=s, max_epochs=4, batch_size=64))
            for s in ("adam", "adam-autograd")]
    new, old = fits
    for a, b in zip(new.psi_layers + new.decoder_layers + [(new.A, new.B)],
                    old.psi_layers + old.decoder_layers + [(old.A, old.B)]):
        for x, y in zip(a, b):
            np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(new.best_epoch, old.best_epoch)
    for key in ("train_loss", "validation_loss"):
        np.testing.assert_allclose(new.history[key], old.history[key], rtol=1e-10)
    np.testing.assert_allclose(new.validation_loss, old.validation_loss, rtol=1e-10)


def test_compiled_epoch_equals_the_numpy_kernel_to_rounding():
    import systems
    Y, U = systems.duffing().random_control_data(30, 80, seed=3)
    cfg = dict(max_epochs=30, batch_size=100, patience=5)
    fits = [fit_koopman_autoencoder(Y, U, [4], AutoencoderConfig(kernel=k, **cfg))
            for k in ("compiled", "numpy")]
    new, old = fits
    if sn_kernel(2, 2, 1, 8, 4, (1.0, 1.0, 1.0)) is None:
        pytest.skip("no C compiler")
    np.testing.assert_array_equal(new.best_epoch, old.best_epoch)
    for key in ("train_loss", "validation_loss"):
        np.testing.assert_allclose(new.history[key], old.history[key], rtol=1e-10)
    for a, b in zip(new.psi_layers + new.decoder_layers + [(new.A, new.B)],
                    old.psi_layers + old.decoder_layers + [(old.A, old.B)]):
        for x, y in zip(a, b):
            np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=1e-9)


def test_compiled_epoch_skips_a_step_that_is_not_finite():
    D, K, J, H, L = 2, 2, 1, 8, 4
    lib = sn_kernel(D, K, J, H, L, (1.0, 1.0, 1.0))
    if lib is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(1)
    Y, U = rng.standard_normal((2, 20, D)), rng.standard_normal((2, 19, J))
    theta = _to_theta(_model_params(D, K, J, H, seed=3), D, K, J, H)[0]
    before = theta.copy()
    kern = CompiledSNEpoch(lib, Y, U, theta, [1e-3] * 4, [1.0] * 4)
    Y[0, 3, 0] = np.inf
    # Windows 0..3 of sequence 0 hold the infinite sample; 20.. (sequence 1) do not.
    loss = kern.epoch(np.array([[0, 1], [16, 17]]))
    assert not np.isfinite(loss) and kern.taken[0] == 1 and np.isfinite(theta).all()
    assert not np.array_equal(theta, before)


def test_adam_keeps_the_layout_of_the_parameters():
    # The blocks of the flat vector hold every parameter once, the dummy column of [A | 0 | B] aside.
    D, K, J, H = 3, 2, 2, 5
    params = _model_params(D, K, J, H, seed=0)
    n = sum(r * c for r, c in _theta_layout(D, K, J, H))
    assert n == sum(p[0].numel() for p in params) + K
    assert np.count_nonzero(_to_theta(params, D, K, J, H)) == n - K
