"""The four methods and design_pole_placement: training, identification, persistence, errors."""

import casadi as ca
import control
import numpy as np
import pytest
import torch

import systems
from koopman_place import (design_many, design_pole_placement, fit_koopman_autoencoder,
                           fit_linear_model, load_controller)
from koopman_place.engine import _errors, closed_loop_runs, policy_gradient_loss, run_rngs
from koopman_place._sn_solvers import _losses, _windows
from koopman_place.identification import AutoencoderConfig

LAM = 0.96 * np.exp(0.2j)
POLES = [LAM, np.conj(LAM)]
TINY = dict(max_epochs=6, eval_every=3, n_validation=3, batch_size=3, T=60, n_sequences=6,
            pretrain_epochs=3)


def _linear_plant(noise_std=0.0):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    Ac = np.array([[0.0, 1.0], [-2.0, -0.3]])
    Bc = np.array([[0.0], [1.0]])
    rhs = ca.mtimes(ca.DM(Ac), x) + ca.mtimes(ca.DM(Bc), u)
    plant = systems.ControlSystem(states=x, inputs=u, rhs=rhs, state_bounds=(-1e3, 1e3),
                                  input_bounds=(-20, 20), initial_state=(-1, 1),
                                  noise_std=noise_std, name="linear")
    return plant, Ac, Bc


@pytest.mark.parametrize("method", ["sl", "sn", "rl", "koopman"])
@pytest.mark.parametrize("name", list(systems.SYSTEMS))
def test_every_method_trains_on_every_system(name, method):
    plant = systems.SYSTEMS[name]()
    ctrl = design_pole_placement(plant, POLES, method=method, seed=0, **TINY)
    assert ctrl.method == method and ctrl.plant is plant
    errs = ctrl.evaluate(n_runs=4, seed=1, per_run=True, T=60)
    assert errs.shape == (4,) and np.isfinite(errs).all() and (errs >= 0).all()
    for v in ctrl.policy.params.values():
        assert torch.isfinite(v).all()
    u = ctrl(np.zeros((3, plant.n_outputs)))
    assert u.shape == (3, plant.n_inputs) and np.isfinite(u).all()
    if method == "rl":
        with pytest.raises(AttributeError, match="model-free"):
            ctrl.A
        assert not hasattr(ctrl, "F")
    else:
        assert ctrl.F.shape == (plant.n_inputs, ctrl.A.shape[0]) and np.isfinite(ctrl.F).all()
    if method in ("rl", "koopman"):
        assert ctrl.info["stop_epoch"] == 6
        assert len(ctrl.history["mean_reward"]) == 6


def test_sl_recovers_a_linear_plant_and_places_its_poles():
    plant, Ac, Bc = _linear_plant()
    ctrl = design_pole_placement(plant, POLES, method="sl", seed=0, n_sequences=5)
    ref = control.c2d(control.ss(Ac, Bc, np.eye(2), 0), plant.dt, method="zoh")
    np.testing.assert_allclose(ctrl.A, ref.A, atol=1e-8)
    np.testing.assert_allclose(ctrl.B, ref.B, atol=1e-8)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(ctrl.A - ctrl.B @ ctrl.F)),
                               np.sort_complex(POLES), atol=1e-10)
    np.testing.assert_allclose(ctrl.F, np.atleast_2d(control.acker(ctrl.A, ctrl.B, POLES)),
                               rtol=1e-9)
    # Unsaturated linear feedback on a noise-free linear plant: DMD sees the target poles.
    assert ctrl.evaluate(n_runs=5, seed=0) < 1e-6


def test_sl_adds_the_documented_extra_pole_on_rossler():
    plant = systems.rossler()
    ctrl = design_pole_placement(plant, POLES, method="sl", seed=0, n_sequences=5)
    np.testing.assert_allclose(np.sort_complex(ctrl.design_poles),
                               np.sort_complex(POLES + [0.5 * abs(LAM)]), atol=1e-15)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(ctrl.A - ctrl.B @ ctrl.F)),
                               np.sort_complex(ctrl.design_poles), atol=1e-8)
    full = POLES + [0.3]
    ctrl3 = design_pole_placement(plant, full, method="sl", seed=0, n_sequences=5)
    assert len(ctrl3.design_poles) == 3
    ctrl_x = design_pole_placement(plant, POLES, method="sl", seed=0, n_sequences=5,
                                   extra_poles=[0.2])
    assert 0.2 in ctrl_x.design_poles


def test_sn_on_a_linear_plant_reaches_near_zero_prediction_error():
    plant, _, _ = _linear_plant()
    Y, U = plant.random_control_data(20, 60, seed=0)
    cfg = AutoencoderConfig(K=2, max_epochs=100, patience=100, lr=1e-2)
    fit = fit_koopman_autoencoder(Y, U, seeds=[0], config=cfg)
    # Measurement-space prediction error up to L = 4 steps on raw data, relative to the data.
    y, u = _windows(torch.from_numpy(Y)[None], torch.from_numpy(U)[None], 4)
    with torch.no_grad():
        loss = _losses(fit.psi_layers, fit.decoder_layers, fit.A, fit.B, y, u, (0.0, 0.0, 1.0))
    rel = loss.item() / Y.var(axis=(0, 1)).mean()
    assert rel < 1e-3, rel
    assert fit.history["validation_loss"][0, -1] < fit.history["validation_loss"][0, 0] / 100


def test_koopman_gradients_reach_a_b_and_psi():
    plant = systems.vanderpol()
    (ctrl,) = design_many(plant, [(POLES, 0)], "sn", **TINY)
    policy = ctrl.policy
    rng = run_rngs([0], "train")[0]
    B, T = 6, 60
    x0 = plant.sample_initial_states(B, rng)
    ey = plant.measurement_noise(rng, B, T)
    eu = 2.0 * rng.standard_normal((B, T - 1, 1))
    Y, U, _ = closed_loop_runs(plant, policy, x0, T, None, ey, eu)
    r = -_errors(Y, np.broadcast_to(policy.poles[0], (B, 2)), 5)
    layers, ok = policy.layers()
    assert bool(ok.all())
    loss = policy_gradient_loss(layers, torch.from_numpy(Y)[None], torch.from_numpy(U)[None],
                                torch.from_numpy(r)[None], torch.tensor([5.0 ** 0.5]), 0.99)
    loss.sum().backward()
    for name in ("A", "B", "psi.0.weight", "psi.0.bias", "psi.1.weight", "psi.1.bias"):
        g = policy.params[name].grad
        assert g is not None and torch.isfinite(g).all() and g.abs().max() > 0, name


def test_koopman_is_initialised_from_the_sn_fit_of_its_seed():
    plant = systems.duffing()
    fits = {}
    (sn,) = design_many(plant, [(POLES, 3)], "sn", sn_fits=fits, **TINY)
    (ours,) = design_many(plant, [(POLES, 3)], "koopman", sn_fits=fits,
                          **dict(TINY, max_epochs=0, init="sn", sn_restarts=1))
    assert list(fits) == [3]
    np.testing.assert_array_equal(sn.A, ours.A)
    y = np.random.default_rng(0).standard_normal((5, 2))
    np.testing.assert_array_equal(sn(y), ours(y))


def test_save_load_round_trip(tmp_path):
    plant = systems.fitzhugh_nagumo()
    y = np.random.default_rng(0).standard_normal((7, 2)) * 2
    for method in ("sl", "sn", "rl", "koopman"):
        ctrl = design_pole_placement(plant, POLES, method=method, seed=1, **TINY)
        path = tmp_path / f"{method}.npz"
        ctrl.save(path)
        back = load_controller(path)
        np.testing.assert_array_equal(back(y), ctrl(y))
        np.testing.assert_array_equal(back(y, clip=False), ctrl(y, clip=False))
        assert back.method == method and repr(back) == repr(ctrl)
        np.testing.assert_array_equal(back.poles, ctrl.poles)
        assert back.evaluate(n_runs=3, T=60) == ctrl.evaluate(n_runs=3, T=60)
        if method != "rl":
            np.testing.assert_array_equal(back.F, ctrl.F)
        for k, v in ctrl.history.items():
            np.testing.assert_array_equal(back.history[k], v)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    custom = systems.ControlSystem(states=x, inputs=u, rhs=ca.vertcat(x[1], -x[0] + u),
                                   state_bounds=(-5, 5), input_bounds=(-1, 1), name="custom")
    ctrl = design_pole_placement(custom, POLES, method="sl", n_sequences=5)
    ctrl.save(tmp_path / "custom.npz")
    # Self-contained: the user-defined plant comes back from its serialised equations.
    back = load_controller(tmp_path / "custom.npz")
    assert back.plant.name == "custom" and back.plant is not custom
    np.testing.assert_array_equal(back(y), ctrl(y))
    assert back.evaluate(n_runs=3, T=60) == ctrl.evaluate(n_runs=3, T=60)
    np.testing.assert_array_equal(load_controller(tmp_path / "custom.npz", plant=custom)(y), ctrl(y))
    # A customised paper plant keeps its customisation.
    plant = systems.vanderpol(initial_state=((-1, -1), (1, 1)), rk4_substeps=20)
    ctrl = design_pole_placement(plant, POLES, method="sl", n_sequences=5)
    ctrl.save(tmp_path / "vdp.npz")
    back = load_controller(tmp_path / "vdp.npz")
    np.testing.assert_array_equal(back.plant.initial_state, plant.initial_state)
    assert back.plant.rk4_substeps == 20
    assert back.evaluate(n_runs=3, T=60) == ctrl.evaluate(n_runs=3, T=60)
    with pytest.raises(ValueError, match="n_states"):
        load_controller(tmp_path / "vdp.npz", plant=systems.rossler())


def test_same_seed_same_controller():
    plant = systems.vanderpol()
    y = np.random.default_rng(0).standard_normal((9, 2))
    for method in ("sn", "rl", "koopman"):
        a = design_pole_placement(plant, POLES, method=method, seed=4, **TINY)
        b = design_pole_placement(plant, POLES, method=method, seed=4, **TINY)
        c = design_pole_placement(plant, POLES, method=method, seed=5, **TINY)
        np.testing.assert_array_equal(a(y, clip=False), b(y, clip=False))
        assert not np.array_equal(a(y, clip=False), c(y, clip=False))


def test_controller_simulate_and_evaluate_paths_agree():
    plant = systems.vanderpol()
    ctrl = design_pole_placement(plant, POLES, method="sl", n_sequences=5)
    Y, U, X = ctrl.simulate(4, T=80, seed=2)
    Yc, Uc, Xc = ctrl.simulate(4, T=80, seed=2, integrator="cvodes")
    assert Y.shape == (4, 80, 2) and U.shape == (4, 79, 1)
    np.testing.assert_allclose(X, Xc, atol=1e-6)
    np.testing.assert_allclose(U, Uc, atol=1e-5)
    e_fast = ctrl.evaluate(n_runs=4, seed=2, T=80, per_run=True)
    e_cv = ctrl.evaluate(n_runs=4, seed=2, T=80, per_run=True, integrator="cvodes")
    np.testing.assert_allclose(e_fast, e_cv, atol=1e-5)
    x0 = np.array([[1.0, 0.0]])
    Y1, _, X1 = ctrl.simulate(x0, T=20)
    np.testing.assert_array_equal(X1[:, 0], x0)


def test_bad_input_gives_clear_errors():
    plant = systems.vanderpol()
    with pytest.raises(ValueError, match="conjugate"):
        design_pole_placement(plant, [0.9 + 0.1j, 0.8], method="sl")
    with pytest.raises(ValueError, match="at most 2 poles"):
        design_pole_placement(plant, [0.9, 0.8, 0.7], method="sl")
    with pytest.raises(ValueError, match="needs 3 poles"):
        design_pole_placement(systems.rossler(), [0.9, 0.8], method="sl", extra_poles=[0.1, 0.2])
    with pytest.raises(ValueError, match="method must be one of"):
        design_pole_placement(plant, POLES, method="lqr")
    with pytest.raises(TypeError, match="unexpected keyword.*learning_rate"):
        design_pole_placement(plant, POLES, learning_rate=1e-3)
    with pytest.raises(TypeError, match="seed"):
        design_pole_placement(plant, POLES, seed=0.5)
    with pytest.raises(TypeError, match="ControlSystem"):
        design_pole_placement("vanderpol", POLES)
    # Runs too short for a rank-2 Hankel DMD: refused up front, for every method.
    for method in ("koopman", "sl", "sn", "linearize", "pathwise", "rl"):
        with pytest.raises(ValueError, match=r"2 poles need .* min\(2 \* 5, 6 - 5\) = 1.*raise T"):
            design_pole_placement(plant, POLES, method=method, T=6)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    two_inputs = systems.ControlSystem(states=x, inputs=u, rhs=ca.vertcat(x[1] + u[0], u[1]),
                                       state_bounds=(-5, 5), input_bounds=(-1, 1))
    for method in ("koopman", "sl", "sn", "rl"):
        # Several inputs: place() instead of Ackermann (tests/test_multi_input.py).
        two = design_pole_placement(two_inputs, POLES, method=method, **TINY)
        assert two(np.zeros(2)).shape == (2,)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    unbounded = systems.ControlSystem(states=x, inputs=u, rhs=ca.vertcat(x[1], u))
    with pytest.raises(ValueError, match="no finite input bounds"):
        design_pole_placement(unbounded, POLES, method="koopman")
    ctrl = design_pole_placement(plant, POLES, method="sl", n_sequences=5)
    with pytest.raises(ValueError, match=r"y must have shape \(\.\.\., 2\)"):
        ctrl(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        ctrl(np.array([np.nan, 0.0]))


def test_fit_linear_model_checks_its_data():
    with pytest.raises(ValueError, match="U must have shape"):
        fit_linear_model(np.zeros((2, 10, 2)), np.zeros((2, 10, 1)))
    with pytest.raises(ValueError, match="rank deficient"):
        fit_linear_model(np.zeros((2, 10, 2)), np.zeros((2, 9, 1)))


def test_to_statespace_measurement_output_is_the_decoder_linearisation():
    plant = systems.vanderpol()
    (ctrl,) = design_many(plant, [(POLES, 0)], "sn", **TINY)
    y0 = np.array([0.3, -0.2])
    ss = ctrl.to_statespace(output="measurement", at=y0)
    assert ss.C.shape == (2, 2) and ss.dt == plant.dt
    np.testing.assert_allclose(ss.poles(), ctrl.to_statespace().poles())
    # Finite differences of the decoder around g0 = psi(y0).
    with torch.no_grad():
        g0 = ctrl.policy.psi(torch.from_numpy(y0).reshape(1, 1, 2)).numpy().ravel()

    def decode(g):
        h = g
        for i, (W, b) in enumerate(ctrl._decoder):
            h = W @ h + b
            if i < len(ctrl._decoder) - 1:
                h = np.maximum(h, 0)
        return h
    eps = 1e-7
    fd = np.stack([(decode(g0 + eps * e) - decode(g0 - eps * e)) / (2 * eps) for e in np.eye(2)], 1)
    np.testing.assert_allclose(ss.C, fd, atol=1e-6)
    with pytest.raises(ValueError, match="output must be"):
        ctrl.to_statespace(output="decoder")


def test_initialisation_selection_keeps_the_best_candidate():
    """The chosen start has the lowest validation error of all candidates, and training never loses it."""
    import warnings
    plant = systems.vanderpol()
    lam = 0.96 * np.exp(0.2j)
    jobs = [([lam, np.conj(lam)], 0), ([1.0, 1.0], 1)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ctrls = design_many(plant, jobs, "koopman", **dict(TINY, max_epochs=0, n_sequences=20,
                                                              restarts=0, probe_epochs=0))
        trained = design_many(plant, jobs, "koopman", **dict(TINY, n_sequences=20))
    for c, t in zip(ctrls, trained):
        v = c.info["init_validation"]
        assert set(v) >= {"sn", "sl"} and any(k.startswith("local") for k in v)
        sel = c.info["init_selection"]
        assert c.info["init"] == min(sel, key=sel.get)
        # The re-scored leaders are the best on the validation runs.
        assert set(sel) == set(sorted(v, key=lambda n: (v[n], n))[:len(sel)])
        # Epoch 0 validates the chosen start on the same runs: same number.
        assert c.info["best_validation_error"] == v[c.info["init"]]
        assert t.info["best_validation_error"] <= t.info["init_validation"][t.info["init"]]
