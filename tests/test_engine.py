"""The training engine: REINFORCE gradient, masked Adam, early stopping, skipped steps, determinism."""

import casadi as ca
import numpy as np
import pytest
import torch

import systems
from koopman_place.engine import (TrainConfig, _errors, closed_loop_runs, evaluate_policies,
                                  policy_gradient_loss, run_rngs, train_policy_gradient)
from koopman_place.nn import mlp_init
from koopman_place.optim import BatchedAdam
from koopman_place.policies import KoopmanPolicy, MLPPolicy

VDP_POLES = [0.96 * np.exp(0.2j), 0.96 * np.exp(-0.2j)]


def _scalar_plant():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    return systems.ControlSystem(states=x, inputs=u, rhs=-0.5 * x + u, state_bounds=(-1e3, 1e3),
                                 input_bounds=(-1e3, 1e3), initial_state=(-1, 1), noise_std=1e-2,
                                 name="scalar")


def _linear_policy(P, w, b=0.0):
    W = torch.full((P, 1, 1), float(w), dtype=torch.float64)
    return MLPPolicy([(W, torch.full((P, 1), float(b), dtype=torch.float64))])


def test_rollout_shapes_clipping_and_noise():
    plant = systems.vanderpol()
    policy = MLPPolicy(mlp_init((2, 8, 1), seeds=[0, 1]))
    rng = np.random.default_rng(0)
    x0, ey = plant.sample_initial_states(4, rng), plant.measurement_noise(rng, 4, 50)
    eu = 3.0 * rng.standard_normal((4, 49, 1))
    Y, U, X = closed_loop_runs(plant, policy, x0, 50, np.array([0, 0, 1, 1]), ey, eu)
    assert Y.shape == (4, 50, 2) and U.shape == (4, 49, 1) and X.shape == (4, 50, 2)
    np.testing.assert_allclose(Y - X, ey, atol=1e-15)      # identity output plus the given noise
    assert np.abs(U).max() > 5                              # exploration pushes past the bound ...
    # ... and the plant applied the clipped control: CVODES with clip(U) gives the same states.
    _, Xc = plant.simulate(x0, U, noise=False)
    np.testing.assert_allclose(X, Xc, atol=1e-6)
    # Deterministic evaluation: no exploration, noise from the seed only.
    e1 = evaluate_policies(plant, policy, VDP_POLES, n_runs=5, seed=3, T=50)
    e2 = evaluate_policies(plant, policy, VDP_POLES, n_runs=5, seed=3, T=50)
    assert e1.shape == (2, 5)
    np.testing.assert_array_equal(e1, e2)


def test_reinforce_gradient_matches_finite_differences():
    """Scalar linear plant, linear policy u = w y: the REINFORCE estimate of d E[r] / d w
    agrees with a finite-difference estimate (common random numbers) within its standard error."""
    plant = _scalar_plant()
    T, delay, sigma, w = 40, 1, 0.5, -0.3
    target = np.array([0.5])
    P, B = 300, 10                              # 300 independent batches of 10 runs
    rng = np.random.default_rng(0)
    N = P * B
    x0 = plant.sample_initial_states(N, rng)
    ey = plant.measurement_noise(rng, N, T)
    eu = sigma * rng.standard_normal((N, T - 1, 1))

    policy = _linear_policy(P, w)
    Y, U, _ = closed_loop_runs(plant, policy, x0, T, np.repeat(np.arange(P), B), ey, eu)
    rewards = -_errors(Y, np.broadcast_to(target, (N, 1)), delay).reshape(P, B)
    layers, _ = policy.layers()
    loss = policy_gradient_loss(layers, torch.from_numpy(Y).view(P, B, T, 1),
                                torch.from_numpy(U).view(P, B, T - 1, 1),
                                torch.from_numpy(rewards), torch.tensor([sigma]), gamma=1.0)
    loss.sum().backward()
    # With the batch mean as baseline, E[-grad loss] = (B - 1) / B * dE[r]/dw.
    g = -policy.params["0.weight"].grad.view(P).numpy() * B / (B - 1)
    g_pg, se_pg = g.mean(), g.std(ddof=1) / np.sqrt(P)

    h = 1e-3
    r = []
    for ww in (w + h, w - h):
        Yh, _, _ = closed_loop_runs(plant, _linear_policy(1, ww), x0, T, None, ey, eu)
        r.append(-_errors(Yh, np.broadcast_to(target, (N, 1)), delay))
    d = (r[0] - r[1]) / (2 * h)
    g_fd, se_fd = d.mean(), d.std(ddof=1) / np.sqrt(N)

    assert abs(g_fd) > 10 * se_fd                  # a real, non-zero gradient
    assert abs(g_pg - g_fd) < 4 * np.hypot(se_pg, se_fd), (g_pg, se_pg, g_fd, se_fd)
    assert np.sign(g_pg) == np.sign(g_fd)


def test_loss_uses_discounted_returns_and_batch_baseline():
    torch.manual_seed(0)
    P, B, T, D = 1, 3, 4, 1
    Y = torch.randn(P, B, T, D, dtype=torch.float64)
    U = torch.randn(P, B, T - 1, 1, dtype=torch.float64)
    r = torch.tensor([[1.0, 2.0, 6.0]], dtype=torch.float64)
    W = torch.tensor([[[0.7]]], dtype=torch.float64)
    b = torch.tensor([[0.1]], dtype=torch.float64)
    loss = policy_gradient_loss([(W, b)], Y, U, r, torch.tensor([2.0]), gamma=0.9)
    mean = 0.7 * Y[..., :-1, :] + 0.1
    logp = -0.5 * ((U - mean) / 2.0) ** 2
    expected = 0.0
    for n in range(B):
        for t in range(T - 1):
            expected -= 0.9 ** (T - 1 - t - 1) * (r[0, n] - 3.0) * logp[0, n, t, 0] / B
    assert loss.item() == pytest.approx(expected.item(), rel=1e-12)


def test_batched_adam_matches_torch_and_masks():
    torch.manual_seed(1)
    p0 = torch.randn(3, 4, 2, dtype=torch.float64)
    ours = p0.clone().requires_grad_(True)
    ref = [p0[i].clone().requires_grad_(True) for i in range(3)]
    opt = BatchedAdam([ours], lr=1e-2)
    ref_opt = [torch.optim.Adam([r], lr=1e-2) for r in ref]
    masks = [torch.tensor([True, True, False]), torch.tensor([True, False, True]),
             torch.tensor([True, True, True])]
    for k, mask in enumerate(masks * 3):
        g = torch.randn(3, 4, 2, dtype=torch.float64)
        ours.grad = g.clone()
        opt.step(mask)
        for i in range(3):
            if mask[i]:
                ref[i].grad = g[i].clone()
                ref_opt[i].step()
    for i in range(3):
        torch.testing.assert_close(ours[i].detach(), ref[i].detach(), rtol=1e-14, atol=1e-15)
    assert opt.steps.tolist() == [9, 6, 6]


def _koopman_policy(P, B_scale=0.1, seeds=None):
    seeds = list(range(P)) if seeds is None else seeds
    psi = mlp_init((2, 8, 2), seeds)
    A = torch.tensor([[0.98, -0.2], [0.2, 0.98]], dtype=torch.float64).repeat(P, 1, 1)
    B = torch.tensor([[0.0], [B_scale]], dtype=torch.float64).repeat(P, 1, 1)
    return KoopmanPolicy(psi, A, B, VDP_POLES)


SMALL = dict(T=60, batch_size=4, eval_every=5, n_validation=4)


def test_early_stopping_restores_best_parameters():
    plant = systems.vanderpol()
    policy = _koopman_policy(2)
    cfg = TrainConfig(max_epochs=60, patience=20, lr=2e-2, **SMALL)
    res = train_policy_gradient(plant, policy, VDP_POLES, seeds=[0, 1], config=cfg)
    for p, r in enumerate(res):
        assert r.stop_reason in ("patience", "max_epochs")
        v = r.history["validation_error"]
        assert r.best_validation_error == v.min()
        assert r.best_epoch == r.history["validation_epoch"][np.argmin(v)]
        if r.stop_reason == "patience":
            assert r.stop_epoch - r.best_epoch >= 20
        # The returned parameters are the best ones: re-running the fixed validation
        # set with them reproduces the best validation error exactly.
        single = policy.select(p)
        for k, val in r.params.items():
            np.testing.assert_array_equal(single.params[k].detach().numpy()[0], val)
        rngs = run_rngs([p], "validation")
        x0 = plant.sample_initial_states(4, rngs[0])
        ey = plant.measurement_noise(rngs[0], 4, 60)
        Y, _, _ = closed_loop_runs(plant, single, x0, 60, None, ey)
        err = _errors(Y, np.broadcast_to(policy.poles[p], (4, 2)), 5).mean()
        assert err == r.best_validation_error
    assert any(r.best_epoch > 0 for r in res)


def test_patience_stops_early():
    plant = systems.vanderpol()
    policy = MLPPolicy(mlp_init((2, 8, 2, 1), seeds=[0]))
    cfg = TrainConfig(max_epochs=500, patience=10, lr=1e-6, **SMALL)
    (res,) = train_policy_gradient(plant, policy, VDP_POLES, seeds=[0], config=cfg)
    assert res.stop_reason == "patience" and res.stop_epoch < 500
    assert res.stop_epoch - res.best_epoch >= 10


def test_backtrack_returns_to_the_best_with_half_the_rate_only_after_an_improvement():
    """D29: with a backtrack factor just above 1 every validation worse than the best, after
    a first improvement, sends the policy back to its best parameters with fresh Adam moments
    and half its rate; before that improvement, and without a backtrack, it is the paper's run."""
    plant = systems.vanderpol()
    cfg = dict(max_epochs=60, patience=100, lr=2e-2, **SMALL)
    r0 = train_policy_gradient(plant, _koopman_policy(1), VDP_POLES, [1], TrainConfig(**cfg))[0]
    assert r0.history["backtrack_epoch"].size == 0
    policy = _koopman_policy(1)
    seen = {}

    def record(info):
        seen[info["epoch"]] = {k: v.detach().clone() for k, v in policy.params.items()}

    r = train_policy_gradient(plant, policy, VDP_POLES, [1],
                              TrainConfig(backtrack=1.0 + 1e-9, **cfg), callback=record)[0]
    back = r.history["backtrack_epoch"]
    ve, vep = r.history["validation_error"], r.history["validation_epoch"]
    first_gain = vep[np.argmax(ve < ve[0])]
    assert back.size > 0 and back.min() > first_gain > 0
    # Identical to the paper's run up to the first backtrack.
    n = int(back[0])
    np.testing.assert_array_equal(r.history["mean_reward"][:n], r0.history["mean_reward"][:n])
    for e in back:
        # Back at the best parameters so far: those of the last improving validation before e.
        prev = vep[(vep < e)]
        best_at = prev[np.argmin(ve[:len(prev)])]
        for k in seen[e]:
            torch.testing.assert_close(seen[e][k], seen[int(best_at)][k], rtol=0, atol=0)
    # The step after the first backtrack is a fresh Adam step at half the rate (at most lr/2
    # per element, nearly that where the gradient is far above eps).
    step = np.concatenate([(seen[n + 1][k] - seen[n][k]).numpy().ravel() for k in seen[n]])
    assert np.abs(step).max() <= 1e-2 * (1 + 1e-12)
    np.testing.assert_allclose(np.abs(step).max(), 1e-2, rtol=1e-6)
    assert r.best_validation_error == ve.min()
    for bad, err in ((dict(backtrack=1.0), ValueError), (dict(backtrack="10"), TypeError),
                     (dict(backtrack=np.inf), ValueError), (dict(lr_decay=0.0), ValueError),
                     (dict(lr_decay=None), TypeError)):
        with pytest.raises(err, match=next(iter(bad))):
            TrainConfig(**bad)
    from koopman_place.options import DesignOptions
    # The RL baseline trains with options.train_config(): the paper's, without a backtrack.
    assert DesignOptions().train_config().backtrack is None
    with pytest.raises(ValueError, match="backtrack"):
        DesignOptions(backtrack=0.5)
    with pytest.raises(TypeError, match="backtrack"):
        DesignOptions(backtrack="x")
    assert DesignOptions().backtrack == 10.0 and DesignOptions(backtrack=None).backtrack is None


class _NaNGrad(torch.autograd.Function):
    """Zero in the forward pass; NaN gradient for the rows where `poison` is NaN."""

    @staticmethod
    def forward(ctx, W, poison):
        ctx.save_for_backward(poison)
        return torch.zeros_like(W)

    @staticmethod
    def backward(ctx, grad):
        (poison,) = ctx.saved_tensors
        return torch.where(torch.isnan(poison), torch.full_like(grad, float("nan")), 0 * grad), None


class _NaNGradients(MLPPolicy):
    """Policy 1 of the batch gets NaN gradients on every step."""

    def layers(self):
        layers, ok = super().layers()
        (W, b), = layers
        poison = torch.tensor([0.0, float("nan")], dtype=torch.float64).view(2, 1, 1)
        return [(W + _NaNGrad.apply(W, poison), b)], ok


def test_non_finite_steps_are_skipped():
    plant = systems.vanderpol()
    W = torch.full((2, 1, 2), -0.5, dtype=torch.float64)
    policy = _NaNGradients([(W, torch.zeros(2, 1, dtype=torch.float64))])
    before = policy.params["0.weight"].detach().clone()
    cfg = TrainConfig(max_epochs=10, patience=100, **SMALL)
    res = train_policy_gradient(plant, policy, VDP_POLES, seeds=[0, 1], config=cfg)
    assert res[1].n_skipped == 10 and res[0].n_skipped == 0
    after = policy.params["0.weight"].detach()
    torch.testing.assert_close(after[1], before[1], rtol=0, atol=0)
    assert np.isfinite(res[1].params["0.weight"]).all()


def test_ill_conditioned_ackermann_steps_are_skipped():
    plant = systems.vanderpol()
    policy = _koopman_policy(2)
    with torch.no_grad():
        # A diagonal A with B nearly along one eigenvector: nearly uncontrollable.
        policy.params["A"][1] = torch.tensor([[0.5, 0.0], [0.0, 0.9]])
        policy.params["B"][1] = torch.tensor([[1.0], [1e-12]])
    before = {k: v.detach().clone() for k, v in policy.params.items()}
    cfg = TrainConfig(max_epochs=8, patience=100, **SMALL)
    res = train_policy_gradient(plant, policy, VDP_POLES, seeds=[0, 1], config=cfg)
    assert res[1].n_skipped == 8 and res[0].n_skipped < 8
    for k, v in policy.params.items():
        torch.testing.assert_close(v.detach()[1], before[k][1], rtol=0, atol=0)
        assert np.isfinite(v.detach().numpy()).all()


def test_same_seed_same_result_and_batch_independence():
    plant = systems.vanderpol()
    cfg = TrainConfig(max_epochs=30, patience=100, lr=1e-2, **SMALL)

    def train(seeds, targets):
        policy = _koopman_policy(len(seeds), seeds=[0] * len(seeds))
        return train_policy_gradient(plant, policy, targets, seeds=seeds, config=cfg)

    a = train([7], [VDP_POLES])
    b = train([7], [VDP_POLES])
    c = train([3, 7], [[np.exp(0.1j), np.exp(-0.1j)], VDP_POLES])
    for k in a[0].params:
        np.testing.assert_array_equal(a[0].params[k], b[0].params[k])
        np.testing.assert_array_equal(a[0].params[k], c[1].params[k])
    np.testing.assert_array_equal(a[0].history["mean_reward"], c[1].history["mean_reward"])
    d = train([8], [VDP_POLES])
    assert not np.array_equal(a[0].history["mean_reward"], d[0].history["mean_reward"])


def test_callback_and_bad_config():
    plant = systems.vanderpol()
    seen = []

    def stop_at_3(info):
        seen.append(info["epoch"])
        return info["epoch"] == 3
    res = train_policy_gradient(plant, _koopman_policy(1), VDP_POLES, seeds=[0],
                                config=TrainConfig(max_epochs=50, **SMALL), callback=stop_at_3)
    assert seen == [1, 2, 3] and res[0].stop_reason == "callback" and res[0].stop_epoch == 3

    def interrupt(info):
        if info["epoch"] == 4:
            raise KeyboardInterrupt
    with pytest.warns(RuntimeWarning, match="interrupted at epoch 4"):
        res = train_policy_gradient(plant, _koopman_policy(1), VDP_POLES, seeds=[0],
                                    config=TrainConfig(max_epochs=50, **SMALL), callback=interrupt)
    assert res[0].stop_reason == "interrupted" and res[0].stop_epoch == 4
    assert np.isfinite(res[0].best_validation_error)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=1)
    with pytest.raises(ValueError, match="gamma"):
        TrainConfig(gamma=1.5)
    with pytest.raises(TypeError, match="max_epochs"):
        TrainConfig(max_epochs=1.5)
    with pytest.raises(ValueError, match="seeds"):
        train_policy_gradient(plant, _koopman_policy(2), VDP_POLES, seeds=[0],
                              config=TrainConfig(max_epochs=1, **SMALL))
    with pytest.raises(ValueError, match="conjugat"):
        train_policy_gradient(plant, _koopman_policy(1), [0.9 + 0.1j, 0.8], seeds=[0],
                              config=TrainConfig(max_epochs=1, **SMALL))
