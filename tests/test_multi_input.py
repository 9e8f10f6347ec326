"""Every Ackermann method on a plant with two inputs, through place(); single-input results unchanged."""

import warnings

import numpy as np
import pytest
import torch

import systems
from koopman_place import design_pole_placement, load_controller
from koopman_place.acker import acker
from koopman_place.engine import (TrainConfig, _policy_gradient_grads, policy_gradient_loss,
                                  train_policy_gradient)
from koopman_place.identification import fit_linear_model, identification_data
from koopman_place.nn import mlp_init
from koopman_place.pathwise_train import PathwiseConfig, koopman_policy_from_sl, train_pathwise
from koopman_place.place import gain_parameters, place_np, robust_gain_parameters
from koopman_place.plots import pole_map, root_locus_map
from koopman_place.policies import KoopmanPolicy, policy_from_state
from koopman_place.simulator import fast_simulator

TINY = dict(max_epochs=6, eval_every=3, n_validation=3, batch_size=3, T=60, n_sequences=6,
            pretrain_epochs=3)
L1, L2 = 0.96 * np.exp(0.2j), 0.9 * np.exp(0.1j)
POLES = np.array([L1, np.conj(L1), L2, np.conj(L2)])
METHODS = ["sl", "sn", "koopman", "pathwise", "linearize", "rl"]


@pytest.fixture(scope="module")
def plant():
    return systems.coupled_oscillators()


@pytest.fixture(scope="module")
def designs(plant):
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)     # "never improved on its start"
        for method in METHODS:
            extra = {"pathwise_steps": 3} if method == "pathwise" else {}
            out[method] = design_pole_placement(plant, POLES, method=method, seed=0, **TINY,
                                                **extra)
    return out


def _sorted(z):
    return np.sort_complex(np.round(np.asarray(z, dtype=complex), 12))


# ------------------------------------------------------------------ the plant

def test_plant_dimensions_bounds_and_registration(plant):
    assert (plant.n_states, plant.n_inputs, plant.n_outputs) == (4, 2, 4)
    assert plant.dt == 0.1 and plant.noise_std == 1e-2
    np.testing.assert_array_equal(plant.state_bounds[1], [10] * 4)
    np.testing.assert_array_equal(plant.input_bounds[0], [-5, -5])
    np.testing.assert_array_equal(plant.initial_state[0], [-2] * 4)
    assert systems.SYSTEMS["coupled_oscillators"] is systems.coupled_oscillators
    assert "coupled_oscillators" not in systems.PAPER_SYSTEMS
    assert set(systems.paper_systems()) == set(systems.PAPER_SYSTEMS)
    assert plant.parameters == {"a": 1.0, "b": 1.0, "c": 0.5} and plant.variant == "standard"
    with pytest.raises(TypeError, match="unknown parameter"):
        systems.coupled_oscillators(mu=1.0)
    # Each actuator drives its own oscillator's velocity; the spring couples the two.
    f = plant.rhs_function()
    x = np.array([0.3, -0.2, 0.5, 0.1])
    d = np.asarray(f(x, [1.0, 0.0]) - f(x, [0.0, 0.0])).ravel()
    np.testing.assert_allclose(d, [0, 1, 0, 0], atol=1e-15)
    d = np.asarray(f(x, [0.0, 1.0]) - f(x, [0.0, 0.0])).ravel()
    np.testing.assert_allclose(d, [0, 0, 0, 1], atol=1e-15)
    lhs = np.asarray(f(x, [0.0, 0.0])).ravel()
    vdp = lambda p, v: v * (1 - p ** 2) - p     # noqa: E731
    np.testing.assert_allclose(lhs, [x[1], vdp(x[0], x[1]) + 0.5 * (x[2] - x[0]),
                                     x[3], vdp(x[2], x[3]) + 0.5 * (x[0] - x[2])], atol=1e-15)


def test_rk4_runs_agree_with_cvodes_under_full_bound_random_control(plant):
    rng = np.random.default_rng(5)
    x0 = plant.sample_initial_states(4, rng)
    U = rng.uniform(*plant.input_bounds, size=(4, 199, 2))
    _, X = plant.simulate(x0, U, noise=False)
    Xf = fast_simulator(plant).open_loop(x0, U)
    np.testing.assert_allclose(Xf, X, rtol=0, atol=1e-6)


# --------------------------------------------------------------- the designs

@pytest.mark.parametrize("method", METHODS)
def test_every_method_designs_for_two_inputs(designs, plant, method):
    ctrl = designs[method]
    u = ctrl(np.zeros((3, 4)))
    assert u.shape == (3, 2) and np.isfinite(u).all()
    errs = ctrl.evaluate(n_runs=4, seed=1, per_run=True, T=60)
    assert errs.shape == (4,) and np.isfinite(errs).all()
    if method == "rl":
        return
    K = len(POLES)
    assert ctrl.F.shape == (2, K) and ctrl.A.shape == (K, K) and ctrl.B.shape == (K, 2)
    np.testing.assert_allclose(_sorted(np.linalg.eigvals(ctrl.A - ctrl.B @ ctrl.F)),
                               _sorted(POLES), atol=1e-8)
    if method in ("sn", "koopman", "pathwise"):
        G = ctrl.policy.params["G"]
        assert G.shape == (1, 2, K) and torch.isfinite(G).all()
        # The stored gain is the one the policy computes.
        F, _ = ctrl.policy.gain()
        np.testing.assert_allclose(F[0].detach().numpy(), ctrl.F, rtol=0, atol=1e-12)


def test_sl_fits_the_least_squares_model_and_places_on_it(designs, plant):
    ctrl = designs["sl"]
    Y, U = identification_data(plant, [0], TINY["n_sequences"], TINY["T"])
    A, B = fit_linear_model(Y[0], U[0])
    np.testing.assert_allclose(ctrl.A, A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ctrl.B, B, rtol=0, atol=1e-12)
    # u = -F y: the policy is the linear law itself.
    y = np.random.default_rng(0).uniform(-0.1, 0.1, (5, 4))
    np.testing.assert_allclose(ctrl(y, clip=False), -y @ ctrl.F.T, rtol=0, atol=1e-12)


def test_sn_policy_reproduces_its_model_gain(designs):
    ctrl = designs["sn"]
    y = np.random.default_rng(1).uniform(-1, 1, (6, 4))
    with torch.no_grad():
        g = ctrl.policy.psi(torch.from_numpy(y)[None]).numpy()[0]
    np.testing.assert_allclose(ctrl(y, clip=False), -g @ ctrl.F.T, rtol=0, atol=1e-12)


def test_save_load_round_trip_keeps_G(designs, tmp_path):
    for method in ("koopman", "sn", "sl"):
        ctrl = designs[method]
        path = tmp_path / f"{method}.npz"
        ctrl.save(path)
        back = load_controller(path)
        for k, v in ctrl.policy.params.items():
            assert torch.equal(back.policy.params[k], v), k
        np.testing.assert_array_equal(back.F, ctrl.F)
        y = np.linspace(-1, 1, 8).reshape(2, 4)
        np.testing.assert_array_equal(back(y), ctrl(y))
        assert back.plant.n_inputs == 2
    state = designs["koopman"].policy.state_dict()
    assert state["params"]["G"].shape == (1, 2, 4)
    assert torch.equal(policy_from_state(state).params["G"], designs["koopman"].policy.params["G"])


def test_state_space_views_and_export_for_two_inputs(designs):
    ctrl = designs["koopman"]
    ss = ctrl.to_statespace()
    assert (ss.ninputs, ss.noutputs, ss.nstates) == (2, 4, 4)
    np.testing.assert_allclose(_sorted(ctrl.closed_loop().poles()), _sorted(POLES), atol=1e-8)
    f = ctrl.to_casadi()
    y = np.array([0.3, -0.5, 1.0, 0.2])
    np.testing.assert_allclose(np.asarray(f(y)).ravel(), ctrl(y), rtol=0, atol=1e-12)


def test_root_locus_and_pole_map_for_two_inputs(designs):
    ctrl = designs["sn"]
    data = root_locus_map(ctrl, gains=[0.0, 0.25, 0.5, 2.0, 10.0])
    np.testing.assert_array_equal(data.gains, [0.0, 0.25, 0.5, 1.0, 2.0, 10.0])
    assert data.loci.shape == (6, 4)
    A, B, F = ctrl.A, ctrl.B, ctrl.F
    for k, row in zip(data.gains, data.loci):
        np.testing.assert_allclose(_sorted(row), _sorted(np.linalg.eigvals(A - k * B @ F)),
                                   atol=1e-10)
    np.testing.assert_allclose(_sorted(data.at_design), _sorted(POLES), atol=1e-8)
    np.testing.assert_allclose(_sorted(data.loci[0]), _sorted(np.linalg.eigvals(A)), atol=1e-10)
    assert data.rldata.loci.shape == (6, 4)
    default = root_locus_map(ctrl)
    assert default.gains[0] == 0.0 and default.gains[-1] == 1e3 and 1.0 in default.gains
    assert np.isfinite(default.loci).all()
    pm = pole_map(ctrl, n_runs=4, T=60)
    assert pm.measured.shape == (4, 4)
    np.testing.assert_allclose(_sorted(pm.designed), _sorted(POLES), atol=1e-8)
    np.testing.assert_allclose(_sorted(pm.open_loop), _sorted(np.linalg.eigvals(A)), atol=1e-12)
    assert pm.mae == pytest.approx(ctrl.evaluate(n_runs=4, T=60))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from koopman_place import pzmap, rlocus
    for ax in (rlocus(ctrl), pzmap(pm)):
        plt.close(ax.figure)


# ------------------------------------------------------------- the policy

def _policy(P=2, seed=0):
    rng = np.random.default_rng(seed)
    psi = mlp_init((4, 8, 4), seeds=list(range(P)))
    A = torch.from_numpy(0.9 * np.eye(4) + 0.05 * rng.standard_normal((P, 4, 4)))
    B = torch.from_numpy(0.1 * rng.standard_normal((P, 4, 2)))
    return KoopmanPolicy(psi, A, B, POLES)


def test_policy_gain_places_the_poles_and_starts_at_the_robust_G():
    policy = _policy()
    A, B = policy.params["A"].detach(), policy.params["B"].detach()
    np.testing.assert_array_equal(policy.params["G"].detach().numpy(),
                                  robust_gain_parameters(A, B, POLES).numpy())
    F, cond = policy.gain()
    assert F.shape == (2, 2, 4) and (cond < 1e8).all()
    for p in range(2):
        np.testing.assert_allclose(_sorted(np.linalg.eigvals((A[p] - B[p] @ F[p].detach()).numpy())),
                                   _sorted(POLES), atol=1e-10)
        np.testing.assert_allclose(F[p].detach().numpy(), place_np(A[p], B[p], POLES),
                                   rtol=0, atol=1e-10)
    # A given gain is reproduced through gain_parameters.
    import control
    Fc = np.asarray(control.place(A[0].numpy(), B[0].numpy(), POLES))
    G0 = gain_parameters(A[0], B[0], Fc, POLES)
    one = KoopmanPolicy([(W[:1], b[:1]) for W, b in policy.psi_layers()], A[:1], B[:1], POLES,
                        G=G0[None])
    np.testing.assert_allclose(one.gain()[0][0].detach().numpy(), Fc, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match=r"G must have shape \(P, J, K\)"):
        KoopmanPolicy(policy.psi_layers(), A, B, POLES, G=torch.zeros(2, 4, 2))
    # select() keeps each member's G.
    assert torch.equal(policy.select(1).params["G"][0], policy.params["G"][1])


def test_engine_gradient_in_G_matches_finite_differences():
    policy = _policy(P=2)
    rng = np.random.default_rng(3)
    P, Bn, T = 2, 3, 12
    Y = torch.from_numpy(rng.uniform(-1, 1, (P, Bn, T, 4)))
    U = torch.from_numpy(rng.uniform(-1, 1, (P, Bn, T - 1, 2)))
    rewards = torch.from_numpy(rng.uniform(-1, 0, (P, Bn)))
    sigma = torch.tensor([1.5, 2.0], dtype=torch.float64)
    gamma = 0.99
    # The engine's path: detached layers, the loss gradient by hand, the policy's backward.
    layers, ok, backward = policy._training_layers()
    assert ok.all()
    discount = gamma ** torch.arange(T - 2, -1, -1, dtype=torch.float64)
    loss, grads = _policy_gradient_grads(layers, Y, U, rewards, sigma, discount)
    for p in policy.params.values():
        p.grad = None
    backward(grads)
    gG = policy.params["G"].grad.clone()
    assert gG.abs().max() > 0

    def total(G):
        with torch.no_grad():
            saved = policy.params["G"].clone()
            policy.params["G"].copy_(G)
            value = float(policy_gradient_loss(policy.layers()[0], Y, U, rewards, sigma,
                                               gamma).sum())
            policy.params["G"].copy_(saved)
        return value
    G0 = policy.params["G"].detach().clone()
    h = 1e-6
    for idx in [(0, 0, 0), (0, 1, 2), (1, 0, 3), (1, 1, 1)]:
        e = torch.zeros_like(G0)
        e[idx] = h
        fd = (total(G0 + e) - total(G0 - e)) / (2 * h)
        assert gG[idx].item() == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_engine_and_pathwise_train_G(plant):
    policy = koopman_policy_from_sl(plant, POLES, seed=0, n_sequences=6, T=60)
    assert "G" in policy.params
    G0 = policy.params["G"].detach().clone()
    seen = []

    def record(info):
        seen.append(policy.params["G"].detach().clone())
    cfg = TrainConfig(max_epochs=4, eval_every=2, n_validation=2, batch_size=3, T=60,
                      progress=False)
    train_policy_gradient(plant, policy, POLES, [0], cfg, callback=record)
    assert len(seen) == 4 and not torch.equal(seen[-1], G0)
    assert all(torch.isfinite(g).all() for g in seen)

    policy = koopman_policy_from_sl(plant, POLES, seed=0, n_sequences=6, T=60)
    seen.clear()
    train_pathwise(plant, policy, POLES, [0],
                   PathwiseConfig(max_steps=3, T=60, batch_size=2, n_validation=2),
                   callback=record)
    assert len(seen) == 3 and not torch.equal(seen[-1], G0)


# --------------------------------------------------- single input unchanged

# A tiny design on vanderpol computed with the code before several inputs
# were supported (same seed, same options): the numbers must not move.
_BEFORE = {
    "koopman": ([[1.3715860974767864, 3.446699557233035]], 0.5948527638458558, 0.0703229086687701),
    "sn": ([[0.33407806414355534, -0.2775233175534382]], 1.2874387245781438, 0.18160528299124085),
    "sl": ([[1.0154976430986218, 2.8857475797235432]], -3.901245222822165, 0.09008452696493818),
}


@pytest.mark.parametrize("method", sorted(_BEFORE))
def test_single_input_designs_are_bit_identical_to_before(method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        # D15-D17, D21 and D23 switched off reproduce the earlier proposed method exactly.
        off = dict(init_gain_scales=(1.0,), probe_epochs=0, init_selection_runs=1, sn_restarts=1,
                   starts=1)
        ctrl = design_pole_placement(systems.vanderpol(), [0.9, 0.8], method=method, seed=0,
                                     **TINY, **(off if method == "koopman" else {}))
    F, total, err = _BEFORE[method]
    assert ctrl.F.tolist() == F
    assert float(sum(v.detach().sum() for v in ctrl.policy.params.values())) == total
    assert ctrl.evaluate(n_runs=5, T=60, seed=3) == err
    assert "G" not in ctrl.policy.params


def test_single_input_gain_is_ackermann_exactly():
    rng = np.random.default_rng(0)
    psi = mlp_init((2, 8, 3), seeds=[0, 1])
    A = torch.from_numpy(rng.standard_normal((2, 3, 3)))
    B = torch.from_numpy(rng.standard_normal((2, 3, 1)))
    poles = [0.5, 0.3 + 0.2j, 0.3 - 0.2j]
    policy = KoopmanPolicy(psi, A, B, poles)
    assert set(policy.params) == {"psi.0.weight", "psi.0.bias", "psi.1.weight", "psi.1.bias",
                                  "A", "B"}
    F, _ = policy.gain()
    ref = acker(A, B, policy.poles, safe=True)[0]
    assert torch.equal(F, ref)
    layers, _ = policy.layers()
    W, b = psi[-1]
    torch.testing.assert_close(layers[-1][0], -(ref @ W), rtol=1e-12, atol=1e-13)
