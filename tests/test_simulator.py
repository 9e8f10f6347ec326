"""The compiled fixed-step fast path against the CVODES reference."""

import numpy as np
import pytest
import torch

import systems
from koopman_place import _compiled
from koopman_place.nn import flatten_layers, mlp_forward, mlp_init
from koopman_place.simulator import FastSimulator, fast_simulator


@pytest.mark.parametrize("name", list(systems.SYSTEMS))
def test_open_loop_matches_cvodes(name):
    plant = systems.SYSTEMS[name]()
    rng = np.random.default_rng(0)
    x0 = plant.sample_initial_states(8, rng)
    # Uniform random control at the full bound: the hardest case, the identification data.
    U = rng.uniform(*plant.input_bounds, size=(8, 199, plant.n_inputs))
    _, X = plant.simulate(x0, U, noise=False)
    Xf = fast_simulator(plant).open_loop(x0, U)
    np.testing.assert_allclose(Xf, X, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", list(systems.SYSTEMS))
def test_closed_loop_matches_cvodes(name):
    """Same x0, the same controls and the same noise draws give the same runs as CVODES."""
    plant = systems.SYSTEMS[name]()
    D, J = plant.n_outputs, plant.n_inputs
    rng = np.random.default_rng(1)
    N, T = 6, 200
    layers = mlp_init((D, 8, J), seeds=[3, 4])
    sim = fast_simulator(plant, (D, 8, J))
    x0 = plant.sample_initial_states(N, rng)
    ey = plant.measurement_noise(rng, N, T)
    eu = 2.0 * rng.standard_normal((N, T - 1, J))
    pidx = np.array([0, 1, 0, 1, 0, 1])
    Y, U, X = sim.closed_loop(x0, flatten_layers(layers), T, pidx, ey, eu)
    # The recorded controls are the policy mean plus the exploration noise.
    with torch.no_grad():
        for p in (0, 1):
            mine = [(W[p:p + 1], b[p:p + 1]) for W, b in layers]
            mean = mlp_forward(mine, torch.from_numpy(Y[pidx == p, :-1].reshape(1, -1, D)))
            np.testing.assert_allclose(U[pidx == p], mean.numpy().reshape(-1, T - 1, J) + eu[pidx == p],
                                       rtol=0, atol=1e-12)
    # CVODES fed the same (clipped by the plant) controls, and the same noise.
    _, Xc = plant.simulate(x0, U, noise=False)
    np.testing.assert_allclose(X, Xc, rtol=0, atol=1e-6)
    np.testing.assert_allclose(Y, Xc + ey, rtol=0, atol=1e-6)
    lo, hi = plant.state_bounds
    assert (X >= lo).all() and (X <= hi).all()


def test_closed_loop_against_cvodes_rollout():
    """Closing the loop on CVODES with the same policy and noise reproduces the fast runs."""
    plant = systems.vanderpol()
    layers = mlp_init((2, 8, 1), seeds=[0])
    sim = fast_simulator(plant, (2, 8, 1))
    rng = np.random.default_rng(2)
    x0 = plant.sample_initial_states(3, rng)
    E = plant.measurement_noise(np.random.default_rng(9), 3, 200)
    Y, U, X = sim.closed_loop(x0, flatten_layers(layers), 200, ey=E)

    def policy(y):
        with torch.no_grad():
            return mlp_forward(layers, torch.from_numpy(y)[None]).numpy()[0]
    Yc, Uc, Xc = plant.rollout(policy, x0, T=200, seed=np.random.default_rng(9))
    np.testing.assert_allclose(X, Xc, rtol=0, atol=1e-6)
    np.testing.assert_allclose(plant.clip_input(U), Uc, rtol=0, atol=1e-6)


def test_clipping_in_fast_path():
    import casadi as ca
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    plant = systems.ControlSystem(states=x, inputs=u, rhs=u, state_bounds=(-1, 0.35),
                                  input_bounds=(-2, 1), noise_std=0.0)
    sim = FastSimulator(plant, (1, 1))
    # u = 0 * y + 1000 saturates at the input bound 1 at once; x ramps by 0.1 and
    # is clipped at 0.35.
    Y, U, X = sim.closed_loop(np.zeros((1, 1)), np.array([[0.0, 1000.0]]), 6)
    np.testing.assert_array_equal(U, np.full((1, 5, 1), 1000.0))
    np.testing.assert_allclose(X[0, :, 0], [0, 0.1, 0.2, 0.3, 0.35, 0.35], atol=1e-12)
    Y, U, X = sim.closed_loop(np.zeros((1, 1)), np.array([[0.0, -1000.0]]), 4)
    np.testing.assert_allclose(X[0, :, 0], [0, -0.2, -0.4, -0.6], atol=1e-12)
    np.testing.assert_array_equal(sim.open_loop(np.zeros((1, 1)), U), X)


def test_vm_fallback_equals_compiled(monkeypatch):
    plant = systems.fitzhugh_nagumo()
    compiled = FastSimulator(plant, (2, 8, 1))
    assert compiled.backend == "compiled"
    monkeypatch.setenv("KOOPMAN_PLACE_NO_COMPILE", "1")
    assert not _compiled.compiler_available()
    vm = FastSimulator(plant, (2, 8, 1))
    assert vm.backend == "casadi-vm"
    rng = np.random.default_rng(0)
    x0 = plant.sample_initial_states(4, rng)
    theta = flatten_layers(mlp_init((2, 8, 1), seeds=[1, 2]))
    pidx = np.array([0, 1, 1, 0])
    ey, eu = plant.measurement_noise(rng, 4, 40), rng.standard_normal((4, 39, 1))
    for a, b in zip(compiled.closed_loop(x0, theta, 40, pidx, ey, eu),
                    vm.closed_loop(x0, theta, 40, pidx, ey, eu)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    U = rng.uniform(-5, 5, (4, 39, 1))
    np.testing.assert_allclose(compiled.open_loop(x0, U), vm.open_loop(x0, U), rtol=1e-12, atol=1e-12)


def test_bad_arguments():
    plant = systems.vanderpol()
    with pytest.raises(ValueError, match="layer_sizes"):
        FastSimulator(plant, (3, 8, 1))
    sim = fast_simulator(plant, (2, 8, 1))
    with pytest.raises(ValueError, match="theta"):
        sim.closed_loop(np.zeros((1, 2)), np.zeros((1, 5)), 10)
    with pytest.raises(ValueError, match="policy_index"):
        sim.closed_loop(np.zeros((2, 2)), np.zeros((1, sim.n_theta)), 10, np.array([0, 1]))
    with pytest.raises(ValueError, match="ey"):
        sim.closed_loop(np.zeros((1, 2)), np.zeros((1, sim.n_theta)), 10, ey=np.zeros((1, 9, 2)))


def _user_plant():
    """A plant whose step uses functions and branches the paper plants do not (sin, exp, if_else)."""
    import casadi as ca
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -ca.sin(x[0]) - 0.1 * ca.exp(-x[1] ** 2) * x[1]
                     + ca.if_else(x[0] > 0, 0.5, -0.5) * u)
    return systems.ControlSystem(x, u, rhs, dt=0.05, state_bounds=(-3, 3), input_bounds=(-1, 1),
                                 initial_state=(-1, 1), output=[x[0], x[1] ** 2])


@pytest.mark.parametrize("name", list(systems.SYSTEMS) + ["user"])
@pytest.mark.parametrize("lanes", [2, 8])
def test_lanes_are_bitwise_the_one_run_loop(name, lanes):
    """Several runs per compiled step (any lane count, any N) give exactly the one-run numbers."""
    plant = _user_plant() if name == "user" else systems.SYSTEMS[name]()
    D, J = plant.n_outputs, plant.n_inputs
    rng = np.random.default_rng(2)
    one = FastSimulator(plant, (D, 8, 2, J), lanes=1)
    many = FastSimulator(plant, (D, 8, 2, J), lanes=lanes)
    if not _compiled.compiler_available():
        pytest.skip("no C compiler")
    assert (one.lanes, many.lanes) == (1, lanes)
    theta = 0.7 * rng.standard_normal((3, one.n_theta))
    # Full groups only; a last run alone (one-run driver); a padded last group.
    for N in (2 * lanes, 2 * lanes + 1, 2 * lanes + 3, 3):
        T = 60
        pidx = rng.integers(0, 3, N)
        x0 = plant.sample_initial_states(N, rng)
        ey = plant.measurement_noise(rng, N, T)
        eu = rng.standard_normal((N, T - 1, J))
        for a, b in zip(one.closed_loop(x0, theta, T, pidx, ey, eu),
                        many.closed_loop(x0, theta, T, pidx, ey, eu)):
            np.testing.assert_array_equal(a, b)
        # Without noise arrays (the drivers' zero inputs).
        for a, b in zip(one.closed_loop(x0, theta, T, pidx), many.closed_loop(x0, theta, T, pidx)):
            np.testing.assert_array_equal(a, b)


def test_lanes_keep_the_sign_of_zero_in_relu():
    """-0.0 reaching fmax/fmin takes the C library's answer in the lane code too."""
    plant = systems.vanderpol()
    one = FastSimulator(plant, (2, 8, 2, 1), lanes=1)
    many = FastSimulator(plant, (2, 8, 2, 1), lanes=4)
    theta = np.full((1, one.n_theta), -0.0)
    x0 = np.array([[0.5, -0.5], [-0.3, 0.2], [0.0, -0.0], [1.0, 1.0], [-1.0, 0.0]])
    for a, b in zip(one.closed_loop(x0, theta, 30), many.closed_loop(x0, theta, 30)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(np.signbit(a), np.signbit(b))


def test_lanes_report_the_same_run_and_step():
    """In a group, a later run that diverges first does not hide an earlier run's divergence."""
    import casadi as ca
    from systems import SimulationError
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    plant = systems.ControlSystem(x, u, 1e3 * x ** 5 + u, state_bounds=(-1e300, 1e300),
                                  input_bounds=(-1, 1), initial_state=(-1, 1))
    x0 = np.array([[0.0], [0.3], [0.0], [3.0], [0.0]])   # run 3 diverges first, run 1 later
    reports = []
    for lanes in (1, 4):
        sim = FastSimulator(plant, (1, 2, 1), lanes=lanes)
        with pytest.raises(SimulationError) as info:
            sim.closed_loop(x0, np.zeros((1, sim.n_theta)), T=40)
        reports.append((info.value.run, info.value.step))
    assert reports[0] == reports[1] and reports[0][0] == 1


def test_lane_source_refuses_what_it_does_not_know():
    import casadi as ca
    x = ca.MX.sym("x", 2)
    f = ca.Function("f", [x], [ca.mtimes(ca.DM([[1, 2], [3, 4]]), x)])
    assert _compiled.lane_source(f, 4, "f_lanes") is None
    xs = ca.SX.sym("x", 2)
    code = _compiled.lane_source(ca.Function("g", [xs], [ca.sin(xs[0]) * xs[1]]), 4, "g_lanes")
    assert code.startswith("static int g_lanes(") and "kp_vec a0, a1;" in code
