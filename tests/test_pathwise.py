"""Pathwise gradients: compiled adjoint vs finite differences and torch autograd, the
differentiable DMD loss vs the reference functions, and the pathwise trainer."""

import itertools

import casadi as ca
import numpy as np
import pytest
import torch

import systems
from koopman_place.dmd import eigenvalue_error, hankel_dmd_eigvals
from koopman_place.dmd_loss import eigenvalue_loss
from koopman_place.nn import flatten_layers, mlp_init
from koopman_place.pathwise import (
    AdjointSimulator,
    adjoint_simulator,
    closed_loop_torch,
    flatten_layers_torch,
)
from koopman_place.pathwise_train import PathwiseConfig, koopman_policy_from_sl, train_pathwise


def pendulum():
    """Damped pendulum around its upright equilibrium (a non-zero state), torque input."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.2 * x[1] + u[0])
    return systems.ControlSystem(x, u, rhs, output=ca.vertcat(x[0] - np.pi, x[1]), dt=0.05,
                                 state_bounds=((-10, -20), (10, 20)), input_bounds=(-3, 3),
                                 initial_state=((np.pi - 0.5, -0.5), (np.pi + 0.5, 0.5)),
                                 noise_std=1e-3, name="pendulum", rk4_substeps=4)


PLANTS = {"vanderpol": systems.vanderpol, "fitzhugh_nagumo": systems.fitzhugh_nagumo,
          "duffing": systems.duffing, "rossler": systems.rossler, "pendulum": pendulum}


def _setup(plant, T=40, N=3, P=2, gain=2.0, seed=0):
    sizes = (plant.n_outputs, 6, plant.n_inputs)
    theta = gain * flatten_layers(mlp_init(sizes, seeds=list(range(seed, seed + P))))
    rng = np.random.default_rng(seed)
    x0 = plant.sample_initial_states(N, rng)
    ey = plant.measurement_noise(rng, N, T)
    pidx = np.arange(N) % P
    wY = rng.standard_normal((N, T, plant.n_outputs))
    wU = rng.standard_normal((N, T - 1, plant.n_inputs))
    return sizes, theta, x0, ey, pidx, wY, wU, rng


@pytest.mark.parametrize("name", list(PLANTS))
def test_adjoint_matches_central_differences(name):
    plant = PLANTS[name]()
    sizes, theta, x0, ey, pidx, wY, wU, rng = _setup(plant)
    sim = AdjointSimulator(plant, sizes)
    T = wY.shape[1]

    def L(th, x=x0):
        Y, U, _ = sim.forward(x, th, T, pidx, ey)
        return (wY * Y).sum() + (wU * U).sum()

    Y, U, X = sim.forward(x0, theta, T, pidx, ey)
    ref_Y, ref_U, _ = sim.fast.closed_loop(x0, theta, T, pidx, ey)
    np.testing.assert_array_equal(Y, ref_Y)
    gth, gx0 = sim.backward(X, theta, wY, wU, pidx, ey)
    h = 1e-6
    for _ in range(2):
        v = rng.standard_normal(theta.shape)
        fd = (L(theta + h * v) - L(theta - h * v)) / (2 * h)
        assert abs(fd - (gth * v).sum()) <= 1e-6 * abs(fd)
    v = rng.standard_normal(x0.shape)
    fd = (L(theta, x0 + h * v) - L(theta, x0 - h * v)) / (2 * h)
    assert abs(fd - (gx0 * v).sum()) <= 1e-6 * abs(fd)


def test_adjoint_through_input_saturation():
    plant = systems.vanderpol()
    sizes, theta, x0, ey, pidx, wY, wU, rng = _setup(plant, gain=6.0, seed=3)
    sim = AdjointSimulator(plant, sizes)
    T = wY.shape[1]
    Y, U, X = sim.forward(x0, theta, T, pidx, ey)
    assert (np.abs(U) > 5).mean() > 0.05   # the clamp is active on part of the run
    gth, _ = sim.backward(X, theta, wY, None, pidx, ey)
    v = rng.standard_normal(theta.shape)
    h = 1e-6
    L = lambda th: (wY * sim.forward(x0, th, T, pidx, ey)[0]).sum()
    fd = (L(theta + h * v) - L(theta - h * v)) / (2 * h)
    assert abs(fd - (gth * v).sum()) <= 1e-6 * abs(fd)


def test_casadi_vm_fallback_gives_the_same_gradient(monkeypatch):
    plant = systems.duffing()
    sizes, theta, x0, ey, pidx, wY, wU, _ = _setup(plant)
    compiled = AdjointSimulator(plant, sizes)
    monkeypatch.setenv("KOOPMAN_PLACE_NO_COMPILE", "1")
    vm_plant = systems.duffing()
    vm = AdjointSimulator(vm_plant, sizes)
    assert vm.backend == "casadi-vm"
    Y, U, X = compiled.forward(x0, theta, wY.shape[1], pidx, ey)
    g1, x1 = compiled.backward(X, theta, wY, wU, pidx, ey)
    g2, x2 = vm.backward(X, theta, wY, wU, pidx, ey)
    np.testing.assert_allclose(g2, g1, rtol=1e-11, atol=1e-11 * np.abs(g1).max())
    np.testing.assert_allclose(x2, x1, rtol=1e-11, atol=1e-11 * np.abs(x1).max())


def _torch_vanderpol_loop(layers, x0, ey, T, dt=0.1, substeps=14):
    """Independent reference: RK4 closed loop of Van der Pol in torch, clamps as in the plant."""
    def f(x, u):
        return torch.stack([x[:, 1], x[:, 1] * (1 - x[:, 0] ** 2) - x[:, 0] + u[:, 0]], 1)
    x = torch.as_tensor(x0)
    ys, us = [], []
    h = dt / substeps
    for t in range(T):
        y = x + torch.as_tensor(ey[:, t])
        ys.append(y)
        if t == T - 1:
            break
        a = y
        for i, (W, b) in enumerate(layers):
            a = a @ W[0].T + b[0]
            if i < len(layers) - 1:
                a = torch.relu(a)
        us.append(a)
        u = a.clamp(-5, 5)
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x = x.clamp(-10, 10)
    return torch.stack(ys, 1), torch.stack(us, 1)


def test_matches_torch_autograd_reference():
    plant = systems.vanderpol()
    T, N = 60, 4
    sizes = (2, 8, 1)
    rng = np.random.default_rng(5)
    x0 = plant.sample_initial_states(N, rng)
    ey = plant.measurement_noise(rng, N, T)
    wY = torch.from_numpy(rng.standard_normal((N, T, 2)))
    wU = torch.from_numpy(rng.standard_normal((N, T - 1, 1)))
    grads = []
    outs = []
    for which in ("adjoint", "torch"):
        layers = mlp_init(sizes, seeds=[7])
        if which == "adjoint":
            Y, U = closed_loop_torch(plant, flatten_layers_torch(layers), x0, T, ey=ey,
                                     layer_sizes=sizes)
        else:
            Y, U = _torch_vanderpol_loop(layers, x0, ey, T)
        ((wY * Y).sum() + (wU * U).sum()).backward()
        outs.append(Y.detach().numpy())
        grads.append(np.concatenate([t.grad.reshape(-1).numpy() for l in layers for t in l]))
    np.testing.assert_allclose(outs[0], outs[1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-8, atol=1e-8 * np.abs(grads[1]).max())


def test_gradient_reaches_koopman_parameters_through_acker():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    policy = koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    rng = np.random.default_rng(0)
    T = 80
    x0, ey = plant.sample_initial_states(3, rng), plant.measurement_noise(rng, 3, T)
    layers, ok = policy.layers()
    assert bool(ok.all())
    Y, _ = closed_loop_torch(plant, flatten_layers_torch(layers), x0, T, ey=ey,
                             layer_sizes=policy.layer_sizes)
    err, _ = eigenvalue_loss(Y, poles)
    err.mean().backward()
    for name in ("A", "B", "psi.0.weight", "psi.1.weight"):
        g = policy.params[name].grad
        assert g is not None and torch.isfinite(g).all() and g.abs().max() > 0

    # Finite differences of the whole chain in A.
    base = {k: v.detach().clone() for k, v in policy.params.items()}
    V = torch.from_numpy(rng.standard_normal(base["A"].shape))

    def loss_at(A):
        policy.load_params({"A": A})
        with torch.no_grad():
            th = flatten_layers(policy.layers()[0])
            Yv, _, _ = adjoint_simulator(plant, policy.layer_sizes).forward(x0, th, T, None, ey)
        return float(eigenvalue_loss(torch.from_numpy(Yv), poles)[0].mean())
    h = 1e-6
    fd = (loss_at(base["A"] + h * V) - loss_at(base["A"] - h * V)) / (2 * h)
    an = float((policy.params["A"].grad * V).sum())
    assert abs(fd - an) <= 1e-5 * abs(fd)


# --------------------------------------------------------------------- DMD loss
def _runs(seed=0, n=4, T=120):
    rng = np.random.default_rng(seed)
    z = (0.95 * np.exp(0.3j)) ** np.arange(T)
    base = np.stack([z.real, z.imag], -1)
    w = (0.7 * np.exp(0.9j)) ** np.arange(T)
    base = base + 0.5 * np.stack([w.imag, w.real], -1)
    return base[None] + 0.05 * rng.standard_normal((n, T, 2))


TARGETS = {1: np.array([0.9]), 2: 0.9 * np.exp([0.2j, -0.2j]),
           3: np.r_[0.9 * np.exp([0.2j, -0.2j]), 0.5]}


@pytest.mark.parametrize("K", [1, 2, 3])
def test_loss_values_match_reference(K):
    Y = _runs()
    lam = hankel_dmd_eigvals(Y, delay=5, rank=K)
    err, ok = eigenvalue_loss(torch.from_numpy(Y), TARGETS[K], 5, "nearest")
    np.testing.assert_allclose(err.numpy(), eigenvalue_error(TARGETS[K], lam), rtol=0, atol=1e-10)
    err1, _ = eigenvalue_loss(torch.from_numpy(Y), TARGETS[K], 5, "one-to-one")
    brute = [min(np.mean(np.abs(TARGETS[K] - l[list(p)])) for p in itertools.permutations(range(K)))
             for l in lam]
    np.testing.assert_allclose(err1.numpy(), brute, rtol=0, atol=1e-10)
    assert bool(ok.all())


@pytest.mark.parametrize("K,matching", [(1, "nearest"), (2, "nearest"), (2, "one-to-one"),
                                        (3, "nearest"), (3, "one-to-one")])
def test_loss_gradient_matches_finite_differences(K, matching):
    Y0 = _runs(seed=1, n=3)
    Y = torch.from_numpy(Y0.copy()).requires_grad_(True)
    err, ok = eigenvalue_loss(Y, TARGETS[K], 5, matching)
    err.sum().backward()
    rng = np.random.default_rng(2)
    f = lambda y: float(eigenvalue_loss(torch.from_numpy(y), TARGETS[K], 5, matching)[0].sum())
    for _ in range(2):
        V = rng.standard_normal(Y0.shape)
        h = 1e-6
        fd = (f(Y0 + h * V) - f(Y0 - h * V)) / (2 * h)
        assert abs(fd - float((Y.grad * torch.from_numpy(V)).sum())) <= 1e-5 * abs(fd)


@pytest.mark.parametrize("matching", ["nearest", "one-to-one"])
@pytest.mark.parametrize("targets", [TARGETS[2], np.array([1.0, 1.0])])
def test_degenerate_runs_give_finite_gradients(matching, targets):
    T = 100
    Y0 = _runs(n=6, T=T)
    Y0[1] = 1.0                                   # constant run (rank 1)
    Y0[2] = 0.0                                   # all zero
    Y0[3, :, 0] = Y0[3, :, 1] = 0.9 ** np.arange(T)   # rank 1, masked singular value
    x = np.array([1.0, 1.0])
    J = np.array([[0.9, 1.0], [0.0, 0.9]])        # repeated DMD eigenvalue 0.9
    for t in range(T):
        Y0[4, t] = x
        x = J @ x
    Y0[5] = 1e-300 * Y0[0]                        # tiny scale
    Y = torch.from_numpy(Y0).requires_grad_(True)
    err, ok = eigenvalue_loss(Y, targets, 5, matching)
    # The loss follows the torch path; at run 4's defective eigenvalue the compiled kernel's
    # rounding moves it by about sqrt(eps) (3e-8).
    ref = eigenvalue_error(targets, hankel_dmd_eigvals(Y0, 5, 2, kernel="torch"))
    if matching == "nearest":
        np.testing.assert_allclose(err.detach().numpy(), ref, rtol=0, atol=1e-10)
    err.sum().backward()
    assert torch.isfinite(err).all() and torch.isfinite(Y.grad).all()
    assert bool(ok[0]) and not ok[1:5].any()
    assert float(Y.grad[1:5].abs().max()) == 0.0


# ---------------------------------------------------------------------- trainer
def _small_config(**kw):
    return PathwiseConfig(**{**dict(max_steps=6, T=80, batch_size=3, n_validation=4,
                                    eval_every=2), **kw})


def test_train_pathwise_is_deterministic_and_independent_of_batch_mates():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    make = lambda: koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    p1 = make()
    r1 = train_pathwise(plant, p1, poles, [3], _small_config())[0]
    p2 = make()
    r2 = train_pathwise(plant, p2, poles, [3], _small_config())[0]
    for k in r1.params:
        np.testing.assert_array_equal(r1.params[k], r2.params[k])
    both = make()
    state = both.state_dict()
    state["params"] = {k: np.concatenate([v, v]) for k, v in state["params"].items()}
    state["poles"] = np.concatenate([state["poles"]] * 2)
    from koopman_place.policies import policy_from_state
    pair = policy_from_state(state)
    rs = train_pathwise(plant, pair, poles, [7, 3], _small_config())
    for k in r1.params:
        np.testing.assert_allclose(rs[1].params[k], r1.params[k], rtol=1e-10, atol=1e-12)
    assert r1.history["mean_reward"].shape == (r1.stop_epoch,)
    assert r1.best_validation_error <= r1.history["validation_error"][0]


def test_train_pathwise_improves_van_der_pol():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    policy = koopman_policy_from_sl(plant, poles, seed=0)
    r = train_pathwise(plant, policy, poles, [0], _small_config(max_steps=10, T=200,
                                                                batch_size=10, n_validation=10))[0]
    assert r.n_skipped == 0
    assert r.best_validation_error < 0.5 * r.history["validation_error"][0]


def test_config_validation():
    with pytest.raises(ValueError, match="matching"):
        PathwiseConfig(matching="best")
    with pytest.raises(TypeError, match="max_steps"):
        PathwiseConfig(max_steps=1.5)
    with pytest.raises(ValueError, match="lr"):
        PathwiseConfig(lr=-1.0)


def test_one_to_one_beyond_enumeration_uses_optimal_assignment():
    rng = np.random.default_rng(4)
    T = 150
    Y0 = rng.standard_normal((2, T, 2)).cumsum(1) * 0.1 + rng.standard_normal((2, T, 2))
    targets = np.r_[0.9 * np.exp([0.2j, -0.2j]), 0.5, 0.3 * np.exp([1j, -1j]), -0.4, 0.1]
    lam = hankel_dmd_eigvals(Y0, 5, 7)
    Y = torch.from_numpy(Y0).requires_grad_(True)
    err, ok = eigenvalue_loss(Y, targets, 5, "one-to-one")
    brute = [min(np.mean(np.abs(targets - l[list(p)])) for p in itertools.permutations(range(7)))
             for l in lam]
    np.testing.assert_allclose(err.detach().numpy(), brute, rtol=0, atol=1e-10)
    err.sum().backward()
    assert torch.isfinite(Y.grad).all()


@pytest.mark.parametrize("N", [3, 8, 13])
def test_adjoint_lanes_match_one_run_at_a_time(N):
    """The lane adjoint sums each run's gradient in its lane: equal to rounding, any N."""
    from koopman_place.nn import flatten_layers, mlp_init
    from koopman_place.pathwise import AdjointSimulator
    plant = systems.vanderpol()
    sizes = (2, 8, 2, 1)
    one, many = AdjointSimulator(plant, sizes, lanes=1), AdjointSimulator(plant, sizes, lanes=4)
    if many.lanes == 1:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(N)
    theta = flatten_layers(mlp_init(sizes, [0, 1]))
    pidx = rng.integers(0, 2, N)
    x0 = plant.sample_initial_states(N, rng)
    ey = plant.measurement_noise(rng, N, 50)
    Y, U, X = one.forward(x0, theta, 50, pidx, ey)
    gY, gU = rng.standard_normal(Y.shape), rng.standard_normal(U.shape)
    for a, b in zip(one.backward(X, theta, gY, gU, pidx, ey), many.backward(X, theta, gY, gU, pidx, ey)):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())
    for a, b in zip(one.backward(X, theta, gY, None, pidx, None), many.backward(X, theta, gY, None, pidx, None)):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())


# ---------------------------------------------------------------------- backtracking
def test_backtrack_returns_to_the_best_parameters_and_lowers_the_learning_rate():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    make = lambda: koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    # A step far too long leaves the basin; with backtrack=1 any worse validation goes back.
    cfg = dict(max_steps=8, eval_every=1, lr=0.5, patience=50)
    free = train_pathwise(plant, make(), poles, [3], _small_config(**cfg))[0]
    assert np.max(free.history["validation_error"]) > 2 * free.best_validation_error
    np.testing.assert_array_equal(free.history["lr"], 0.5)

    r = train_pathwise(plant, make(), poles, [3],
                       _small_config(backtrack=1.0, lr_decay=1e-9, **cfg))[0]
    lr, val = r.history["lr"], r.history["validation_error"]
    k = int(np.flatnonzero(lr < 0.5)[0])  # first step after a backtrack (step k + 1)
    assert k >= 1 and lr[k] == pytest.approx(0.5e-9)
    # The failing check is at step k; from then on the policy sits at its best (a 1e-9 lr).
    best_before = np.min(val[r.history["validation_epoch"] < k])
    assert val[r.history["validation_epoch"] == k][0] > best_before
    np.testing.assert_allclose(val[r.history["validation_epoch"] > k], best_before, rtol=1e-6)
    assert r.best_validation_error == pytest.approx(best_before, rel=1e-6)
    # Same seed, same result; a batch-mate does not change it.
    r2 = train_pathwise(plant, make(), poles, [3], _small_config(backtrack=1.0, lr_decay=1e-9, **cfg))[0]
    for name in r.params:
        np.testing.assert_array_equal(r.params[name], r2.params[name])
    np.testing.assert_array_equal(r.history["lr"], r2.history["lr"])
    from koopman_place.policies import policy_from_state
    state = make().state_dict()
    state["params"] = {n: np.concatenate([v, v]) for n, v in state["params"].items()}
    state["poles"] = np.concatenate([state["poles"]] * 2)
    rs = train_pathwise(plant, policy_from_state(state), poles, [7, 3],
                        _small_config(backtrack=1.0, lr_decay=1e-9, **cfg))
    np.testing.assert_array_equal(rs[1].history["lr"], r.history["lr"])
    for name in r.params:
        np.testing.assert_allclose(rs[1].params[name], r.params[name], rtol=1e-10, atol=1e-12)


def test_backtrack_options_are_checked_and_reach_the_trainer():
    from koopman_place.koopman import _pathwise_config
    from koopman_place.options import DesignOptions
    with pytest.raises(ValueError, match="backtrack"):
        PathwiseConfig(backtrack=0.5)
    with pytest.raises(TypeError, match="backtrack"):
        PathwiseConfig(backtrack="2")
    with pytest.raises(ValueError, match="lr_decay"):
        PathwiseConfig(lr_decay=0.0)
    with pytest.raises(ValueError, match="pathwise_backtrack"):
        DesignOptions(pathwise_backtrack=0.9)
    with pytest.raises(TypeError, match="pathwise_backtrack"):
        DesignOptions(pathwise_backtrack="off")
    with pytest.raises(ValueError, match="pathwise_lr_decay"):
        DesignOptions(pathwise_lr_decay=1.5)
    cfg = _pathwise_config(DesignOptions(pathwise_backtrack=3.0, pathwise_lr_decay=0.25))
    assert (cfg.backtrack, cfg.lr_decay) == (3.0, 0.25)
    assert _pathwise_config(DesignOptions(pathwise_backtrack=None)).backtrack is None


def test_plateau_decay_restores_the_best_parameters_lowers_the_rate_and_then_stops():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    make = lambda: koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    start = {k: v.detach().clone() for k, v in make().params.items()}
    # No validation counts as an improvement (min_delta), so every `patience` steps is a plateau.
    cfg = dict(max_steps=20, eval_every=1, lr=1e-2, patience=3, min_delta=1.0)
    r0 = train_pathwise(plant, make(), poles, [2], _small_config(**cfg))[0]
    assert (r0.stop_epoch, r0.stop_reason) == (3, "patience")

    seen = {}
    policy = make()

    def record(info):
        seen[info["step"]] = {k: v.detach().clone() for k, v in policy.params.items()}

    r = train_pathwise(plant, policy, poles, [2],
                       _small_config(plateau_decays=2, lr_decay=0.5, **cfg), callback=record)[0]
    # Two decays (steps 3 and 6), then the third plateau stops it.
    assert (r.stop_epoch, r.stop_reason, r.best_epoch) == (9, "patience", 0)
    np.testing.assert_array_equal(r.history["lr"], np.repeat([1e-2, 5e-3, 2.5e-3], 3))
    for step in (3, 6):   # each decay puts the policy back at its best (here: its start)
        for k in start:
            torch.testing.assert_close(seen[step][k], start[k], rtol=0, atol=0)
    assert any(not torch.equal(seen[2][k], start[k]) for k in start)
    # Before the first plateau the two runs are the same steps.
    np.testing.assert_array_equal(r.history["mean_reward"][:3], r0.history["mean_reward"])
    with pytest.raises(ValueError, match="plateau_decays"):
        PathwiseConfig(plateau_decays=-1)
    with pytest.raises(TypeError, match="plateau_decays"):
        PathwiseConfig(plateau_decays=1.5)
    from koopman_place.koopman import _pathwise_config
    from koopman_place.options import DesignOptions
    with pytest.raises(ValueError, match="pathwise_plateau_decays"):
        DesignOptions(pathwise_plateau_decays=-2)
    assert _pathwise_config(DesignOptions(pathwise_plateau_decays=4)).plateau_decays == 4


def test_cosine_schedule_follows_the_formula_and_changes_the_steps():
    plant = systems.vanderpol()
    poles = 0.96 * np.exp([0.2j, -0.2j])
    make = lambda: koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    cfg = dict(max_steps=4, lr=1e-2)
    r = train_pathwise(plant, make(), poles, [1], _small_config(lr_schedule="cosine", **cfg))[0]
    s = np.arange(4)
    np.testing.assert_allclose(r.history["lr"], 1e-2 * 0.5 * (1 + np.cos(np.pi * s / 4)),
                               rtol=1e-15)
    c = train_pathwise(plant, make(), poles, [1], _small_config(**cfg))[0]
    np.testing.assert_array_equal(c.history["lr"], 1e-2)
    # The first step has the full rate either way; later steps differ.
    assert r.history["mean_reward"][1] == c.history["mean_reward"][1]
    assert any(not np.array_equal(r.params[k], c.params[k]) for k in r.params)
    with pytest.raises(ValueError, match="lr_schedule"):
        PathwiseConfig(lr_schedule="step")
    from koopman_place.koopman import _pathwise_config
    from koopman_place.options import DesignOptions
    with pytest.raises(ValueError, match="pathwise_lr_schedule"):
        DesignOptions(pathwise_lr_schedule="linear")
    assert _pathwise_config(DesignOptions(pathwise_lr_schedule="cosine")).lr_schedule == "cosine"
