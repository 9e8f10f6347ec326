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
