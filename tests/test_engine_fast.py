"""The trainer's unchecked and hand-differentiated fast paths against the public, autograd ones."""

import numpy as np
import pytest
import torch

import systems
from koopman_place._validation import _poly_from_canonical, check_pole_batch
from koopman_place.acker import _acker2_backward, _acker2_forward, _acker_fast, acker
from koopman_place.dmd import eigenvalue_error, hankel_dmd_eigvals
from koopman_place.engine import (
    TrainConfig,
    _errors,
    _policy_gradient_grads,
    policy_gradient_loss,
    train_policy_gradient,
)
from koopman_place.nn import mlp_init
from koopman_place.policies import KoopmanPolicy, MLPPolicy

VDP_POLES = [0.96 * np.exp(0.2j), 0.96 * np.exp(-0.2j)]


def _pairs(K, P, rng):
    A = 0.6 * rng.standard_normal((P, K, K))
    B = rng.standard_normal((P, K, 1))
    A[0], B[0] = np.diag(np.linspace(0.5, 0.9, K)), 0.0
    B[0, 0] = 1.0
    B[0, 1:] = 1e-12                              # nearly uncontrollable: rejected
    lam = 0.9 * np.exp(1j * rng.uniform(0.05, 1.0, (P, K // 2)))
    poles = np.concatenate([lam, lam.conj(), np.full((P, K % 2), 0.3)], axis=1)
    return A, B, check_pole_batch(poles)


@pytest.mark.parametrize("K", [2, 3, 4])
def test_acker_fast_matches_autograd_acker(K):
    rng = np.random.default_rng(K)
    A, B, poles = _pairs(K, 50, rng)
    betas = torch.from_numpy(_poly_from_canonical(poles))
    At, Bt = (torch.tensor(A, requires_grad=True), torch.tensor(B, requires_grad=True))
    F_ref, cond_ref = acker(At, Bt, poles, safe=True)
    w = torch.from_numpy(rng.standard_normal(F_ref.shape))
    gA_ref, gB_ref = torch.autograd.grad((F_ref * w).sum(), [At, Bt])
    F, cond = _acker_fast(At, Bt, betas, 1e8)
    gA, gB = torch.autograd.grad((F * w).sum(), [At, Bt])
    assert torch.equal(F, F_ref) and torch.equal(cond, cond_ref)    # same operations
    torch.testing.assert_close(gA, gA_ref, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(gB, gB_ref, rtol=1e-12, atol=1e-13)
    assert not (cond[0] <= 1e8) and (F[0] == 0).all() and (gA[0] == 0).all()
    if K == 2:
        # The closed form of the trainer's K = 2 case: the same to rounding.
        F2, cond2, saved = _acker2_forward(A, B, betas.numpy(), 1e8)
        ok = cond_ref.numpy() <= 1e8
        np.testing.assert_array_equal(cond2 <= 1e8, ok)
        np.testing.assert_allclose(F2, F_ref.detach().numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cond2[ok], cond_ref.numpy()[ok], rtol=1e-10)
        gA2, gB2 = _acker2_backward(saved, w.numpy())
        np.testing.assert_allclose(gA2, gA_ref.numpy(), rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(gB2, gB_ref.numpy(), rtol=1e-11, atol=1e-12)
    torch.autograd.gradcheck(lambda a, b: _acker_fast(a, b, betas[1:4], 1e8)[0],
                             (At.detach()[1:4].clone().requires_grad_(),
                              Bt.detach()[1:4].clone().requires_grad_()))


@pytest.mark.parametrize("P", [1, 3])
def test_hand_written_loss_gradient_is_autograd_bit_for_bit(P):
    torch.manual_seed(P)
    B, T = 4, 30
    layers = [(W.detach(), b.detach()) for W, b in mlp_init((2, 8, 1), range(P))]
    Y = torch.randn(P, B, T, 2, dtype=torch.float64)
    U = torch.randn(P, B, T - 1, 1, dtype=torch.float64)
    r = torch.randn(P, B, dtype=torch.float64)
    sigma = torch.tensor([2.0], dtype=torch.float64)
    leaves = [(W.clone().requires_grad_(), b.clone().requires_grad_()) for W, b in layers]
    loss_ref = policy_gradient_loss(leaves, Y, U, r, sigma, 0.99)
    ref = torch.autograd.grad(loss_ref.sum(), [t for layer in leaves for t in layer])
    discount = 0.99 ** torch.arange(T - 2, -1, -1, dtype=torch.float64)
    loss, grads = _policy_gradient_grads(layers, Y, U, r, sigma, discount)
    assert torch.equal(loss, loss_ref)
    for g_ref, g in zip(ref, [t for layer in grads for t in layer]):
        assert torch.equal(g, g_ref)


def _koopman(P, K=2):
    psi = mlp_init((2, 8, K), range(P))
    A = 0.9 * torch.eye(K, dtype=torch.float64).repeat(P, 1, 1)
    A[:, 0, -1] = 0.2
    B = torch.linspace(0.1, 0.3, K, dtype=torch.float64).view(1, K, 1).repeat(P, 1, 1)
    lam = 0.9 * np.exp(1j * np.linspace(0.1, 0.4, K // 2))
    poles = np.concatenate([lam, lam.conj(), np.full(K % 2, 0.5)])
    return KoopmanPolicy(psi, A, B, poles)


@pytest.mark.parametrize("policy", [_koopman(1), _koopman(3), _koopman(2, K=3),
                                    MLPPolicy(mlp_init((2, 8, 1), [0, 1]))],
                         ids=["koopman-P1", "koopman-P3", "koopman-K3", "mlp"])
def test_training_layers_match_autograd_through_layers(policy):
    layers, ok = policy.layers()
    fast, ok_fast, backward = policy._training_layers()
    assert torch.equal(ok, ok_fast)
    for (W, b), (Wf, bf) in zip(layers, fast):
        torch.testing.assert_close(Wf, W.detach(), rtol=1e-13, atol=1e-15)
        torch.testing.assert_close(bf, b.detach(), rtol=1e-13, atol=1e-15)
    torch.manual_seed(0)
    grads = [(torch.randn_like(W), torch.randn_like(b)) for W, b in fast]
    params = list(policy.params.values())
    outputs = [t for layer in layers for t in layer]
    ref = torch.autograd.grad(outputs, params, [g for pair in grads for g in pair],
                              allow_unused=True)
    for p in params:
        p.grad = None
    backward(grads)
    for p, g_ref in zip(params, ref):
        g_ref = torch.zeros_like(p) if g_ref is None else g_ref
        torch.testing.assert_close(p.grad, g_ref, rtol=1e-12, atol=1e-14)
        p.grad = None


def test_fast_errors_equal_public_dmd_and_errors_raise_like_it():
    plant = systems.vanderpol()
    rng = np.random.default_rng(0)
    Y = plant.measurement_noise(rng, 6, 80) + np.sin(0.2 * np.arange(80))[None, :, None]
    targets = np.broadcast_to(check_pole_batch(VDP_POLES), (6, 2))
    ref = eigenvalue_error(targets, hankel_dmd_eigvals(Y, delay=5, rank=2, kernel="torch"))
    np.testing.assert_array_equal(_errors(Y, targets, 5, dmd="torch"), ref)
    # The compiled DMD kernel (D25, the default of both) agrees to rounding.
    np.testing.assert_array_equal(_errors(Y, targets, 5),
                                  eigenvalue_error(targets, hankel_dmd_eigvals(Y, delay=5, rank=2)))
    np.testing.assert_allclose(_errors(Y, targets, 5), ref, rtol=1e-10, atol=1e-13)
    Y[2, 10, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        _errors(Y, targets, 5)
    with pytest.raises(ValueError, match="rank"):
        _errors(Y[:, :8], np.ones((6, 5)), 5)


def test_progress_option():
    assert TrainConfig().progress is None
    assert TrainConfig(progress=True).show_progress() is True
    assert TrainConfig(progress=False).show_progress() is False
    with pytest.raises(TypeError, match="progress"):
        TrainConfig(progress="yes")


def test_progress_false_is_silent(capsys):
    plant = systems.vanderpol()
    policy = MLPPolicy(mlp_init((2, 8, 1), [0]))
    cfg = TrainConfig(max_epochs=3, T=30, batch_size=2, eval_every=2, n_validation=2,
                      progress=False)
    train_policy_gradient(plant, policy, VDP_POLES, [0], cfg)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("name", ["vanderpol", "rossler"])
@pytest.mark.parametrize("sizes", [(8, 2), (8,)], ids=["rl", "koopman-like"])
def test_compiled_score_gradient_is_autograd(name, sizes):
    """The rollout's accumulated score gives the REINFORCE loss and gradient of autograd."""
    from koopman_place.engine import _score_grads
    from koopman_place.nn import flatten_layers
    from koopman_place.simulator import FastSimulator
    plant = systems.SYSTEMS[name]()
    D, J = plant.n_outputs, plant.n_inputs
    P, B, T = 3, 5, 80
    layers = [(W.detach(), b.detach()) for W, b in mlp_init((D, *sizes, J), range(P))]
    sim = FastSimulator(plant, (D, *sizes, J), score=True)
    if not sim.score:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(4)
    sigma = np.full(J, 0.8)
    x0 = plant.sample_initial_states(P * B, rng)
    ey = plant.measurement_noise(rng, P * B, T)
    eu = sigma * rng.standard_normal((P * B, T - 1, J))
    pidx = np.repeat(np.arange(P), B)
    Y, U, X, S = sim.closed_loop_score(x0, flatten_layers(layers), T, 0.99, sigma, pidx, ey, eu)
    # The rollout itself is bitwise that of the plain closed loop.
    for a, b in zip((Y, U, X), sim.closed_loop(x0, flatten_layers(layers), T, pidx, ey, eu)):
        np.testing.assert_array_equal(a, b)
    r = torch.from_numpy(rng.standard_normal((P, B)))
    leaves = [(W.clone().requires_grad_(), b.clone().requires_grad_()) for W, b in layers]
    loss_ref = policy_gradient_loss(leaves, torch.from_numpy(Y).view(P, B, T, D),
                                    torch.from_numpy(U).view(P, B, T - 1, J), r,
                                    torch.from_numpy(sigma), 0.99)
    ref = torch.autograd.grad(loss_ref.sum(), [t for layer in leaves for t in layer])
    loss, grads = _score_grads(layers, torch.from_numpy(S).view(P, B, -1), r)
    torch.testing.assert_close(loss, loss_ref.detach(), rtol=1e-12, atol=1e-14)
    scale = max(float(g.abs().max()) for g in ref)
    for g_ref, g in zip(ref, [t for layer in grads for t in layer]):
        assert g.shape == g_ref.shape
        torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-12 * scale)


def test_compiled_and_torch_score_train_alike():
    """The two gradient paths are the same algorithm: a short training ends at the same numbers."""
    plant = systems.vanderpol()
    out = {}
    for score in ("compiled", "torch"):
        policy = _koopman(2)
        cfg = TrainConfig(max_epochs=40, eval_every=10, T=60, n_validation=4, score=score,
                          progress=False)
        res = train_policy_gradient(plant, policy, VDP_POLES, [0, 1], cfg)
        out[score] = (np.array([r.best_validation_error for r in res]),
                      np.concatenate([p.detach().numpy().ravel() for p in policy.params.values()]))
    np.testing.assert_allclose(out["compiled"][0], out["torch"][0], rtol=1e-8)
    np.testing.assert_allclose(out["compiled"][1], out["torch"][1], rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="score"):
        TrainConfig(score="autograd")
