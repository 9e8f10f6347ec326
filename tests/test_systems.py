"""Systems: CVODES simulation against scipy's solve_ivp, clipping, noise, seeding and bad input."""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import systems

CASES = [(name, variant) for name in systems.SYSTEMS for variant in ("standard", "printed")]


def _reference(plant, x0, U):
    """Per-run, per-step solve_ivp (DOP853, tol 1e-13) with the same ZOH controls and clipping."""
    f = plant.rhs_function()
    N, T1, _ = U.shape
    X = np.empty((N, T1 + 1, plant.n_states))
    X[:, 0] = x0
    Uc = plant.clip_input(U)
    for n in range(N):
        x = x0[n]
        for t in range(T1):
            u = Uc[n, t]
            sol = solve_ivp(lambda _, xx: np.asarray(f(xx, u)).ravel(), (0.0, plant.dt), x,
                            method="DOP853", rtol=1e-13, atol=1e-13)
            x = plant.clip_state(sol.y[:, -1])
            X[n, t + 1] = x
    return X


@pytest.mark.parametrize("name,variant", CASES)
def test_cvodes_matches_solve_ivp(name, variant):
    plant = systems.SYSTEMS[name](variant)
    rng = np.random.default_rng(1)
    x0 = plant.sample_initial_states(1, rng)
    U = rng.uniform(*plant.input_bounds, size=(1, 199, plant.n_inputs))
    Y, X = plant.simulate(x0, U, noise=False)
    np.testing.assert_allclose(X, _reference(plant, x0, U), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(Y, X)


def test_paper_parameters_and_bounds():
    vdp = systems.vanderpol()
    assert vdp.parameters == {"a": 1.0, "b": 1.0}
    assert vdp.dt == 0.1 and vdp.noise_std == 1e-2
    np.testing.assert_array_equal(vdp.state_bounds[1], [10, 10])
    np.testing.assert_array_equal(vdp.input_bounds[1], [5])
    fhn = systems.fitzhugh_nagumo()
    assert fhn.parameters == {"a": 0.7, "b": 0.8, "c": 0.08, "I": 0.8}
    duf = systems.duffing()
    np.testing.assert_array_equal(duf.state_bounds[0], [-5, -5])
    np.testing.assert_array_equal(duf.input_bounds[0], [-10])
    ros = systems.rossler()
    assert ros.n_states == 3
    np.testing.assert_array_equal(ros.state_bounds[1], [20, 20, 20])
    assert systems.vanderpol(a=2.0).parameters["a"] == 2.0
    with pytest.raises(TypeError, match="unknown parameter"):
        systems.vanderpol(mu=2.0)
    with pytest.raises(ValueError, match="variant"):
        systems.rossler(variant="textbook")


def _rhs_value(plant, x, u):
    return np.asarray(plant.rhs_function()(x, u)).ravel()


def test_variants_follow_spec():
    x, u = np.array([0.3, -0.7, 1.1]), np.array([0.4])
    a, b, c = 0.2, 0.2, 5.7
    std = [-x[1] - x[2], x[0] + a * x[1] + u[0], b + x[2] * (x[0] - c)]
    printed = [-x[1] - x[0], x[0] - a * x[1] + u[0], b + x[0] * x[2] - c * x[2]]
    np.testing.assert_allclose(_rhs_value(systems.rossler(), x, u), std, rtol=1e-15)
    np.testing.assert_allclose(_rhs_value(systems.rossler("printed"), x, u), printed, rtol=1e-15)
    x2 = x[:2]
    a, b, c, I = 0.7, 0.8, 0.08, 0.8
    x1dot = x2[0] - x2[0] ** 3 / 3 - x2[1] + I
    np.testing.assert_allclose(_rhs_value(systems.fitzhugh_nagumo(), x2, u),
                               [x1dot, c * (x2[0] + a - b * x2[1]) + u[0]], rtol=1e-15)
    np.testing.assert_allclose(_rhs_value(systems.fitzhugh_nagumo("printed"), x2, u),
                               [x1dot, c * (x2[0] - a - b * x2[1]) + u[0]], rtol=1e-15)


def test_textbook_fitzhugh_nagumo_oscillates_and_printed_settles():
    x0 = np.array([[0.0, 0.0]])
    U = np.zeros((1, 999, 1))
    _, X = systems.fitzhugh_nagumo().simulate(x0, U, noise=False)
    assert np.ptp(X[0, 500:, 0]) > 3.0          # x1 swings over about [-1.9, 1.9]
    _, X = systems.fitzhugh_nagumo("printed").simulate(x0, U, noise=False)
    assert np.ptp(X[0, 500:, 0]) < 1e-2          # slowly settling to a fixed point


def _ramp_plant(**kw):
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    return systems.ControlSystem(states=x, inputs=u, rhs=u, **kw)


def test_input_clipping():
    plant = _ramp_plant(input_bounds=(-1, 2), state_bounds=(-100, 100), noise_std=0)
    U = np.array([[[5.0], [-3.0], [0.5]]])
    _, X = plant.simulate(np.zeros((1, 1)), U, noise=False)
    np.testing.assert_allclose(X[0, :, 0], [0, 0.2, 0.1, 0.15], atol=1e-10)
    Y, Uapplied, X2 = plant.rollout(lambda y: np.full((y.shape[0], 1), 7.0), np.zeros((1, 1)), T=4)
    np.testing.assert_array_equal(Uapplied, np.full((1, 3, 1), 2.0))
    np.testing.assert_allclose(X2[0, :, 0], [0, 0.2, 0.4, 0.6], atol=1e-10)


def test_state_clipping_after_each_step():
    plant = _ramp_plant(input_bounds=(-5, 5), state_bounds=(-0.25, 0.3), noise_std=0)
    _, X = plant.simulate(np.zeros((1, 1)), np.full((1, 6, 1), 1.0), noise=False)
    np.testing.assert_allclose(X[0, :, 0], [0, 0.1, 0.2, 0.3, 0.3, 0.3, 0.3], atol=1e-10)
    _, X = plant.simulate(np.full((1, 1), 0.3), np.full((1, 2, 1), -5.0), noise=False)
    np.testing.assert_allclose(X[0, :, 0], [0.3, -0.2, -0.25], atol=1e-10)


def test_measurement_noise_std():
    plant = systems.vanderpol()
    Y, U = plant.random_control_data(n_sequences=20, T=200, seed=3)
    # Recover the true states by re-simulating the same controls without noise.
    x0 = plant.sample_initial_states(20, np.random.default_rng(3))
    _, X = plant.simulate(x0, U, noise=False)
    noise = Y - X
    assert abs(noise.std() - 1e-2) < 3e-4
    assert abs(noise.mean()) < 3e-4


def test_seeds_reproduce_and_differ():
    plant = systems.duffing()
    Y1, U1 = plant.random_control_data(3, 50, seed=5)
    Y2, U2 = plant.random_control_data(3, 50, seed=5)
    Y3, U3 = plant.random_control_data(3, 50, seed=6)
    np.testing.assert_array_equal(Y1, Y2)
    np.testing.assert_array_equal(U1, U2)
    assert not np.allclose(Y1, Y3) and not np.allclose(U1, U3)
    lo, hi = plant.input_bounds
    assert U1.min() >= lo[0] and U1.max() <= hi[0] and np.ptp(U1) > 0.8 * (hi[0] - lo[0])
    x0 = np.zeros((2, 2))
    Ya, _ = plant.simulate(x0, np.zeros((2, 9, 1)), seed=1)
    Yb, _ = plant.simulate(x0, np.zeros((2, 9, 1)), seed=1)
    Yc, _ = plant.simulate(x0, np.zeros((2, 9, 1)), seed=2)
    np.testing.assert_array_equal(Ya, Yb)
    assert not np.array_equal(Ya, Yc)


def test_batched_step_equals_single_runs():
    plant = systems.rossler()
    rng = np.random.default_rng(0)
    x = plant.sample_initial_states(4, rng)
    u = rng.uniform(-10, 10, (4, 1))
    xb = plant.step(x, u)
    for i in range(4):
        np.testing.assert_array_equal(plant.step(x[i:i + 1], u[i:i + 1])[0], xb[i])


def test_user_defined_system_with_output_and_rollout():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    xdot = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.2 * x[1] + u)
    plant = systems.ControlSystem(states=x, inputs=u, rhs=xdot, output=ca.vertcat(ca.sin(x[0]), x[1]),
                                  state_bounds=(-10, 10), input_bounds=(-2, 2),
                                  initial_state=(-1, 1), name="pendulum", noise_std=0.0)
    assert plant.n_outputs == 2 and plant.name == "pendulum"
    x0 = np.array([[0.5, 0.0], [-0.2, 0.1]])
    Y, U, X = plant.rollout(lambda y: -2.0 * y[:, 1:2], x0, T=30, seed=0)
    assert Y.shape == (2, 30, 2) and U.shape == (2, 29, 1) and X.shape == (2, 30, 2)
    np.testing.assert_allclose(Y[..., 0], np.sin(X[..., 0]), rtol=1e-14)
    np.testing.assert_allclose(U[..., 0], np.clip(-2.0 * Y[:, :-1, 1], -2, 2))


def _sym():
    return ca.SX.sym("x", 2), ca.SX.sym("u", 1)


def test_bad_construction():
    x, u = _sym()
    rhs = ca.vertcat(x[1], u)
    with pytest.raises(ValueError, match="dt"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, dt=0.0)
    with pytest.raises(ValueError, match="dt"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, dt=-0.1)
    with pytest.raises(TypeError, match="dt"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, dt="0.1")
    with pytest.raises(ValueError, match="state_bounds.*lo > hi"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, state_bounds=(1, -1))
    with pytest.raises(ValueError, match="input_bounds.*lo > hi"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, input_bounds=([2], [1]))
    with pytest.raises(ValueError, match="state_bounds"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, state_bounds=([0, 0, 0], [1, 1, 1]))
    with pytest.raises(ValueError, match="rhs has shape"):
        systems.ControlSystem(states=x, inputs=u, rhs=x[0])
    with pytest.raises(TypeError, match="states"):
        systems.ControlSystem(states=np.zeros(2), inputs=u, rhs=rhs)
    with pytest.raises(ValueError, match="neither states nor inputs"):
        systems.ControlSystem(states=x, inputs=u, rhs=ca.vertcat(x[1], ca.SX.sym("k")))
    with pytest.raises(ValueError, match="noise_std"):
        systems.ControlSystem(states=x, inputs=u, rhs=rhs, noise_std=-1)


def test_bad_simulation_input():
    plant = systems.vanderpol()
    with pytest.raises(ValueError, match="x0 must have shape"):
        plant.simulate(np.zeros((2, 3)), np.zeros((2, 5, 1)))
    with pytest.raises(ValueError, match="U must have shape"):
        plant.simulate(np.zeros((2, 2)), np.zeros((3, 5, 1)))
    with pytest.raises(ValueError, match="U must have shape"):
        plant.simulate(np.zeros((2, 2)), np.zeros((2, 5, 2)))
    with pytest.raises(ValueError, match="x0 contains non-finite"):
        plant.simulate(np.array([[np.nan, 0.0]]), np.zeros((1, 5, 1)))
    with pytest.raises(ValueError, match="U contains non-finite"):
        plant.simulate(np.zeros((1, 2)), np.full((1, 5, 1), np.inf))
    with pytest.raises(ValueError, match="u contains non-finite"):
        plant.step(np.zeros((1, 2)), np.array([[np.nan]]))
    with pytest.raises(ValueError, match="u must have shape"):
        plant.step(np.zeros((1, 2)), np.zeros((2, 1)))
    with pytest.raises(TypeError, match="policy must be callable"):
        plant.rollout(None, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="policy returned non-finite"):
        plant.rollout(lambda y: np.full((1, 1), np.nan), np.zeros((1, 2)), T=3)
    with pytest.raises(ValueError, match="T must be"):
        plant.rollout(lambda y: np.zeros((1, 1)), np.zeros((1, 2)), T=1)
    with pytest.raises(ValueError, match="n_sequences"):
        plant.random_control_data(0, 10)
    x, u = _sym()
    unbounded = systems.ControlSystem(states=x, inputs=u, rhs=ca.vertcat(x[1], u))
    with pytest.raises(ValueError, match="no finite input bounds"):
        unbounded.random_control_data(2, 10)


def test_measurement_noise_into_out_is_the_same_draw():
    plant = systems.vanderpol()
    a = plant.measurement_noise(np.random.default_rng(4), 3, 20)
    out = np.empty((3, 20, plant.n_outputs))
    b = plant.measurement_noise(np.random.default_rng(4), 3, 20, out=out)
    assert b is out
    np.testing.assert_array_equal(a, out)
    with pytest.raises(ValueError, match="out"):
        plant.measurement_noise(np.random.default_rng(4), 3, 20, out=np.empty((3, 21, 2)))
