"""The straight-through derivative of the state clamp in the pathwise adjoint."""

import casadi as ca
import numpy as np
import pytest

import systems
from koopman_place import DesignOptions
from koopman_place.koopman import _pathwise_config
from koopman_place.nn import flatten_layers, mlp_init
from koopman_place.pathwise import AdjointSimulator, adjoint_simulator
from koopman_place.pathwise_train import PathwiseConfig, koopman_policy_from_sl, train_pathwise


def _runs(plant, gain, seed=0, T=60, N=4, P=2):
    from test_pathwise import _setup
    sizes, theta, x0, ey, pidx, wY, _, rng = _setup(plant, T=T, N=N, P=P, gain=gain, seed=seed)
    return sizes, theta, x0, ey, pidx, wY, rng


def _saturated(plant, X):
    lo, hi = plant.state_bounds
    return bool(((X <= lo) | (X >= hi)).any())


@pytest.mark.parametrize("mode", ["straight-through", "straight-through-all"])
@pytest.mark.parametrize("name", ["vanderpol", "duffing", "rossler"])
def test_straight_through_is_the_exact_gradient_when_no_state_saturates(name, mode):
    plant = systems.get_system(name)
    sizes, theta, x0, ey, pidx, wY, rng = _runs(plant, gain=1.0)
    exact = AdjointSimulator(plant, sizes)
    st = AdjointSimulator(plant, sizes, clamp_gradient=mode)
    T = wY.shape[1]
    Y, U, X = exact.forward(x0, theta, T, pidx, ey)
    assert not _saturated(plant, X)
    assert (np.abs(U) < plant.input_bounds[1]).all()
    np.testing.assert_array_equal(st.forward(x0, theta, T, pidx, ey)[0], Y)
    g1, x1 = exact.backward(X, theta, wY, None, pidx, ey)
    g2, x2 = st.backward(X, theta, wY, None, pidx, ey)
    np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
    np.testing.assert_allclose(x2, x1, rtol=1e-12, atol=1e-12 * np.abs(x1).max())
    # ... and both are the central difference of the forward pass.
    h = 1e-6
    L = lambda th: (wY * exact.forward(x0, th, T, pidx, ey)[0]).sum()
    v = rng.standard_normal(theta.shape)
    fd = (L(theta + h * v) - L(theta - h * v)) / (2 * h)
    assert abs(fd - (g2 * v).sum()) <= 1e-6 * abs(fd)


def _scalar_plant(bounded, input_bound=5):
    # An unstable scalar plant with a tight state bound: the runs reach it and stay there.
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    return systems.ControlSystem(x, u, 0.5 * x + u, state_bounds=(-1, 1) if bounded else None,
                                 input_bounds=(-input_bound, input_bound) if bounded else None,
                                 initial_state=(0.5, 0.9), dt=0.1,
                                 noise_std=1e-3, name="scalar", rk4_substeps=2)


def test_straight_through_on_a_saturated_run_is_the_unbounded_plants_adjoint():
    plant = _scalar_plant(bounded=True)
    sizes = (1, 4, 1)
    theta = 0.01 * flatten_layers(mlp_init(sizes, seeds=[0]))
    x0 = np.array([[0.8]])
    T = 50
    exact = AdjointSimulator(plant, sizes)
    st = AdjointSimulator(plant, sizes, clamp_gradient="straight-through")
    Y, U, X = exact.forward(x0, theta, T)
    assert (X[0, -10:, 0] == 1.0).all()
    gY = np.zeros_like(Y)
    gY[0, -1] = 1.0
    g_exact, _ = exact.backward(X, theta, gY)
    g_st, _ = st.backward(X, theta, gY)
    # Held at the bound, the last output does not move with theta: the clamp's gradient is 0.
    assert np.abs(g_exact).max() == 0.0
    assert np.abs(g_st).max() > 0.0
    # The surrogate is the adjoint of the same step without a bound, taken at the saved states.
    free = AdjointSimulator(_scalar_plant(bounded=False), sizes)
    g_free, x_free = free.backward(X, theta, gY)
    np.testing.assert_allclose(g_st, g_free, rtol=1e-12, atol=1e-15)
    # Unsaturated, the surrogate is the exact gradient (central differences of the bounded loop).
    gY = np.zeros_like(Y)
    gY[0, 3] = 1.0
    assert (X[0, :5, 0] < 1.0).all()
    g_st, _ = st.backward(X, theta, gY)
    h = 1e-6
    v = np.random.default_rng(0).standard_normal(theta.shape)
    L = lambda th: exact.forward(x0, th, T)[0][0, 3, 0]
    fd = (L(theta + h * v) - L(theta - h * v)) / (2 * h)
    assert abs(fd - (g_st * v).sum()) <= 1e-6 * abs(fd)


def test_clamp_gradient_option_is_checked_and_reaches_the_trainer():
    with pytest.raises(ValueError, match="pathwise_clamp_gradient"):
        DesignOptions(pathwise_clamp_gradient="identity").validate()
    with pytest.raises(ValueError, match="clamp_gradient"):
        PathwiseConfig(clamp_gradient="identity")
    with pytest.raises(ValueError, match="clamp_gradient"):
        AdjointSimulator(systems.vanderpol(), (2, 4, 1), clamp_gradient="identity")
    cfg = _pathwise_config(DesignOptions(pathwise_clamp_gradient="straight-through"))
    assert cfg.clamp_gradient == "straight-through"
    plant = systems.vanderpol()
    assert (adjoint_simulator(plant, (2, 4, 1), clamp_gradient="straight-through")
            is not adjoint_simulator(plant, (2, 4, 1)))


def test_straight_through_training_is_deterministic():
    plant = systems.vanderpol()
    poles = np.array([1.0, 1.0])
    cfg = PathwiseConfig(max_steps=4, T=80, batch_size=3, n_validation=4, eval_every=2,
                         clamp_gradient="straight-through")
    make = lambda: koopman_policy_from_sl(plant, poles, seed=0, n_sequences=20, T=100)
    r1 = train_pathwise(plant, make(), poles, [3], cfg)[0]
    r2 = train_pathwise(plant, make(), poles, [3], cfg)[0]
    for k in r1.params:
        np.testing.assert_array_equal(r1.params[k], r2.params[k])


def test_further_starts_keep_the_better_validation_error_and_three_starts_are_the_default():
    from koopman_place.design import design_many
    plant = systems.vanderpol()
    jobs = [(np.array([1.0, 1.0]), 0), (0.96 * np.exp([0.2j, -0.2j]), 1)]
    small = dict(pathwise_steps=4, pathwise_eval_every=2, T=80, n_validation=4, batch_size=2,
                 init="local", n_sequences=20, init_selection_runs=8)
    one = design_many(plant, jobs, "pathwise", pathwise_starts=1, **small)
    two = design_many(plant, jobs, "pathwise", **small)
    for c1, c2 in zip(one, two):
        assert "pathwise_starts" not in c1.info
        errs = c2.info["pathwise_starts"]
        # Three starts of three model families (D26) where the candidates hold them.
        assert len(errs) == 3 and list(errs)[0] == c1.info["init"]
        assert len({n.split(" x")[0] for n in errs}) == len(errs)
        # The first start trains as it does alone (a policy does not depend on its batch-mates).
        assert errs[c1.info["init"]] == pytest.approx(c1.info["best_validation_error"], rel=1e-10)
        assert c2.info["best_validation_error"] == min(errs.values())
        assert c2.info["init"] == min(errs, key=errs.get)


def test_straight_through_all_passes_the_gradient_through_a_saturated_input():
    # Linear plant: the step's Jacobians do not depend on the point, so the surrogate is the
    # adjoint of the plant without any bound at the saved states.
    plant = _scalar_plant(bounded=True, input_bound=0.05)
    sizes = (1, 4, 1)
    theta = 3.0 * flatten_layers(mlp_init(sizes, seeds=[2]))
    x0 = np.array([[0.6], [0.7]])
    T = 40
    sim = AdjointSimulator(plant, sizes, clamp_gradient="straight-through-all")
    Y, U, X = sim.forward(x0, theta, T)
    assert (np.abs(U) > 0.05).mean() > 0.5
    gY = np.random.default_rng(1).standard_normal(Y.shape)
    g, gx = sim.backward(X, theta, gY)
    free = AdjointSimulator(_scalar_plant(bounded=False), sizes)
    g_free, gx_free = free.backward(X, theta, gY)
    np.testing.assert_allclose(g, g_free, rtol=1e-12, atol=1e-12 * np.abs(g_free).max())
    np.testing.assert_allclose(gx, gx_free, rtol=1e-12, atol=1e-12 * np.abs(gx_free).max())
    g_state_only, _ = AdjointSimulator(plant, sizes, clamp_gradient="straight-through").backward(
        X, theta, gY)
    assert np.abs(g_state_only - g).max() > 1e-3 * np.abs(g).max()
