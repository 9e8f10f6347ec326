"""Start candidates of the proposed method: scaled gains (D15) and the probe of another family (D16)."""

import warnings

import casadi as ca
import control
import numpy as np
import pytest
import torch

import systems
from koopman_place import DesignOptions, design_many, design_pole_placement, fit_linear_model
from koopman_place.initialisation import linear_candidates
from koopman_place.koopman import start_family
from koopman_place.policies import KoopmanPolicy

TINY = dict(max_epochs=6, eval_every=3, n_validation=3, batch_size=3, T=60, n_sequences=20,
            pretrain_epochs=3)
POLES = np.array([0.95 * np.exp(0.2j), 0.95 * np.exp(-0.2j)])


def _law(cand, poles, y):
    psi, A, B = cand
    pol = KoopmanPolicy(psi, A, B, poles[None], max_cond=1e8)
    with torch.no_grad():
        return pol.mean(torch.from_numpy(y)[None])[0].numpy()


def test_scaled_gain_candidates_scale_the_placed_gain():
    """'sl xg' is u = -g k y with k = control.acker on the least-squares model; g = 1 is 'sl'."""
    plant = systems.vanderpol()
    Y, U = plant.random_control_data(20, 100, seed=0)
    opts = DesignOptions(init_gain_scales=(1.0, 1.5, 0.8))
    cands = linear_candidates(Y, U, POLES, 0, opts)
    assert {"sl", "sl x1.5", "sl x0.8"} <= set(cands)
    assert {"local(0.5)", "local(0.5) x1.5"} <= set(cands)
    A, B = fit_linear_model(Y, U)
    k = np.real(np.asarray(control.acker(A, B, POLES))).reshape(1, -1)
    y = np.random.default_rng(1).uniform(-2, 2, (7, 2))
    for name, g in (("sl", 1.0), ("sl x1.5", 1.5), ("sl x0.8", 0.8)):
        np.testing.assert_allclose(_law(cands[name], POLES, y), -g * y @ k.T, atol=1e-8)
    # The local start is affine about its operating point: scaling keeps u at y_e.
    d = _law(cands["local(0.5) x1.5"], POLES, y) - _law(cands["local(0.5) x1.5"], POLES, 0 * y)
    d1 = _law(cands["local(0.5)"], POLES, y) - _law(cands["local(0.5)"], POLES, 0 * y)
    np.testing.assert_allclose(d, 1.5 * d1, atol=1e-8)


def test_gain_scales_one_gives_the_unscaled_candidates_only():
    plant = systems.vanderpol()
    Y, U = plant.random_control_data(20, 100, seed=0)
    names = set(linear_candidates(Y, U, POLES, 0, DesignOptions(init_gain_scales=(1.0,))))
    assert names == {"sl", "local(0.25)", "local(0.5)", "local(1)"}


@pytest.mark.parametrize("bad, err", [((), ValueError), ((1.0, 0.0), ValueError),
                                      ((1.0, -2.0), ValueError), ("1.0", TypeError),
                                      ((1.0, "a"), TypeError), (1.0, TypeError)])
def test_gain_scales_are_checked(bad, err):
    with pytest.raises(err, match="init_gain_scales"):
        DesignOptions(init_gain_scales=bad)


def test_probe_epochs_are_checked():
    with pytest.raises(ValueError, match="probe_epochs"):
        DesignOptions(probe_epochs=-1)
    with pytest.raises(TypeError, match="probe_epochs"):
        DesignOptions(probe_epochs=1.5)


def test_start_family():
    assert start_family("sl x1.1025") == "sl"
    assert start_family("local(0.25) x0.8227") == "local(0.25)"
    assert start_family("local(1)") == "local(1)"
    assert start_family("sn") == "sn"


def test_probe_trains_the_best_start_of_another_family():
    """The probe's start is the best-ranked one of another family, and the result keeps the better."""
    plant = systems.vanderpol()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        c = design_pole_placement(plant, POLES, method="koopman", seed=0, probe_epochs=6,
                                  restarts=0, starts=1, **TINY)
        off = design_pole_placement(plant, POLES, method="koopman", seed=0, probe_epochs=0,
                                    restarts=0, starts=1, **TINY)
    v, sel = c.info["init_validation"], c.info["init_selection"]
    ranking = (sorted(sel, key=lambda n: (sel[n], n))
               + [n for n in sorted(v, key=lambda n: (v[n], n)) if n not in sel])
    first = ranking[0]
    assert off.info["init"] == first
    probe = c.info["probe"]
    assert probe["start"] == next(n for n in ranking if start_family(n) != start_family(first))
    assert "probe" not in off.info
    # The first phase is the same training as without the probe: the result changes only on a win.
    if probe["won"]:
        assert c.info["best_validation_error"] < off.info["best_validation_error"]
        assert probe["best_validation_error"] < off.info["best_validation_error"]
    else:
        assert c.info["best_validation_error"] == off.info["best_validation_error"]
    assert c.info["init"] == (probe["start"] if probe["won"] else first)


def test_probe_that_wins_replaces_the_controller(monkeypatch):
    """Whether the probe wins or not, the controller holds the parameters whose validation error it
    reports. The first training's results are marked infinitely bad so that every probe wins."""
    import dataclasses
    from koopman_place import koopman
    from koopman_place.initialisation import validation_errors
    real, calls = koopman._train, []

    def first_is_noop(plant, policy, jobs, options):
        calls.append(len(jobs))
        out = real(plant, policy, jobs, options)
        if len(calls) == 1:
            out = [dataclasses.replace(r, best_validation_error=np.inf) for r in out]
        return out

    monkeypatch.setattr(koopman, "_train", first_is_noop)
    plant = systems.vanderpol()
    jobs = [(POLES, s) for s in range(6)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ctrls = design_many(plant, jobs, "koopman", probe_epochs=6, restarts=0, starts=1, **TINY)
    # Every probe that moved off its start wins against an infinitely bad result.
    won = [c.info["probe"]["won"] for c in ctrls]
    assert calls[:2] == [6, 6] and any(won) and calls[2:] == [sum(won)]
    for c in (c for c in ctrls if c.info["probe"]["won"]):
        err = validation_errors(plant, c.policy, np.stack([POLES]), [c.info["seed"]],
                                c.options.train_config())
        assert err[0] == pytest.approx(c.info["best_validation_error"], rel=1e-9)
        assert c.info["init"] == c.info["probe"]["start"]


def test_selection_runs_rank_the_leaders_on_all_runs():
    """init_selection_runs=n: the leaders' score is the mean over the validation runs and n - n_val
    further runs, computed here independently from the two streams."""
    from koopman_place.initialisation import SELECTION_LEADERS, select_initialisation, validation_errors
    from koopman_place.koopman import initial_policy
    plant = systems.vanderpol()
    opts = DesignOptions(**dict(TINY, init_selection_runs=7))
    pol, rep, cands = initial_policy(plant, [(POLES, 0)], opts, {})
    r = rep[0]
    assert len(r["selection"]) == min(SELECTION_LEADERS, len(r["validation"]))
    assert r["chosen"] == r["ranking"][0] == min(r["selection"], key=r["selection"].get)
    for name in list(r["selection"])[:3]:
        psi, A, B = cands[0][name]
        one = KoopmanPolicy(psi, A, B, POLES[None], max_cond=1e8)
        cfg = opts.train_config()
        e3 = validation_errors(plant, one, POLES[None], [0], cfg)[0]
        e4 = validation_errors(plant, one, POLES[None], [0], cfg, stream="selection", n_runs=4)[0]
        assert e3 == pytest.approx(r["validation"][name], rel=1e-12)
        assert r["selection"][name] == pytest.approx((3 * e3 + 4 * e4) / 7, rel=1e-12)
    off = initial_policy(plant, [(POLES, 0)], DesignOptions(**dict(TINY, init_selection_runs=3)), {})[1][0]
    assert off["selection"] == {} and off["chosen"] == min(off["validation"], key=off["validation"].get)


def test_a_stalled_design_restarts_from_another_model():
    """No progress (a learning rate too small to move) restarts from the best start of another model."""
    plant = systems.vanderpol()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        c = design_pole_placement(plant, POLES, method="koopman", seed=0, lr=1e-300, restarts=1,
                                  starts=1, **TINY)
        two = design_pole_placement(plant, POLES, method="koopman", seed=0, lr=1e-300, restarts=1,
                                    **TINY)
    tried = c.info["tried_starts"]
    assert c.info["restarts"] == 1 and len(tried) == 2
    assert start_family(tried[0]) != start_family(tried[1])
    v, sel = c.info["init_validation"], c.info["init_selection"]
    ranking = (sorted(sel, key=lambda n: (sel[n], n))
               + [n for n in sorted(v, key=lambda n: (v[n], n)) if n not in sel])
    assert tried[0] == ranking[0]
    assert tried[1] == next(n for n in ranking if start_family(n) != start_family(ranking[0]))
    # The restart never moved either, so the first start stands and the design is flagged.
    assert c.info["init"] == tried[0] and c.info.get("flag") == "no_progress"
    # Two starts side by side (D23, the default): both stall, the restart goes to a third model.
    tried2 = two.info["tried_starts"]
    assert tried2[:2] == tried and two.info["restarts"] == 1 and len(tried2) == 3
    assert len({start_family(n) for n in tried2}) == 3
    assert list(two.info["starts"]) == tried
    assert two.info["init"] == min(two.info["starts"], key=two.info["starts"].get)
    assert two.info["best_validation_error"] == min(two.info["starts"].values())
    assert two.info.get("flag") == "no_progress"


def test_two_starts_train_as_they_would_alone_and_keep_the_better():
    plant = systems.vanderpol()
    jobs = [(POLES, 0), (np.array([1.0, 1.0]), 3)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        one = design_many(plant, jobs, "koopman", starts=1, restarts=0, **TINY)
        two = design_many(plant, jobs, "koopman", restarts=0, **TINY)
    for c1, c2 in zip(one, two):
        errs = c2.info["starts"]
        assert len(errs) == 2 and list(errs)[0] == c1.info["init"]
        # The first start's training does not depend on its batch-mate.
        assert errs[c1.info["init"]] == pytest.approx(c1.info["best_validation_error"], rel=1e-10)
        assert c2.info["init"] == min(errs, key=errs.get)
        assert c2.info["best_validation_error"] == min(errs.values())
    with pytest.raises(ValueError, match="starts"):
        DesignOptions(starts=0)


def test_sn_restarts_keep_the_fit_of_least_held_out_loss():
    # D21: restart 0 is the single fit; the others share its held-out sequences.
    from koopman_place.identification import AutoencoderConfig, fit_koopman_autoencoder, identify_sn
    from koopman_place.koopman import sn_cache_key, sn_fits_for
    plant = systems.vanderpol()
    opts = DesignOptions(**TINY)
    jobs = [(POLES, 4), (POLES, 5)]
    cache = {}
    best = sn_fits_for(plant, jobs, opts, cache, restarts=3)
    assert set(cache) == {"sn_fits", sn_cache_key(3)} and set(best) == {4, 5}
    single = identify_sn(plant, [4], 2, opts)
    np.testing.assert_array_equal(cache["sn_fits"][4].A.numpy(), single.A.numpy())
    # Each restart by hand: same data, same split seed, initialisation seed 4 + k * 100003.
    from koopman_place.identification import identification_data
    Y, U = identification_data(plant, [4], opts.n_sequences, opts.T)
    cfg = opts.autoencoder_config(2)
    losses = [fit_koopman_autoencoder(Y[0], U[0], [4 + k * 100_003], cfg, split_seeds=[4]).validation_loss[0]
              for k in range(3)]
    np.testing.assert_allclose(best[4].history["restart_validation_loss"], losses, rtol=1e-12)
    assert best[4].validation_loss[0] == min(losses)
    # A seed whose single fit exists (the SN baseline ran first) only fits the others.
    cache2 = {"sn_fits": {4: cache["sn_fits"][4]}}
    again = sn_fits_for(plant, [(POLES, 4)], opts, cache2, restarts=3)
    np.testing.assert_array_equal(again[4].A.numpy(), best[4].A.numpy())
    assert AutoencoderConfig().kernel == "compiled"


def test_sn_restarts_one_is_the_single_fit_and_is_checked():
    from koopman_place.identification import identify_sn
    plant = systems.vanderpol()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        c1 = design_pole_placement(plant, POLES, seed=2, sn_restarts=1, init="sn", **TINY)
        c3 = design_pole_placement(plant, POLES, seed=2, init="sn", **TINY)
    assert "sn_restart_validation_loss" not in c1.info
    losses = c3.info["sn_restart_validation_loss"]
    single = identify_sn(plant, [2], 2, DesignOptions(**TINY)).validation_loss[0]
    assert len(losses) == DesignOptions().sn_restarts == 3 and losses[0] == single
    with pytest.raises(ValueError, match="sn_restarts"):
        DesignOptions(sn_restarts=0)
    with pytest.raises(TypeError, match="sn_restarts"):
        DesignOptions(sn_restarts=2.5)


def _oscillator(output, name):
    """A Duffing-like oscillator measured through ``output(x)`` (a list of expressions)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -x[0] - 0.5 * x[0] ** 3 - 0.1 * x[1] + u)
    return systems.ControlSystem(states=x, inputs=u, rhs=rhs, output=output(x),
                                 state_bounds=(-5, 5), input_bounds=(-2, 2),
                                 initial_state=(-1, 1), name=name)


def _position_only_oscillator():
    # Two states, one measurement: two target poles lift y into K = 2 > D = 1.
    return _oscillator(lambda x: [x[0]], "position-only")


def test_more_poles_than_measurements_start_from_the_sn_fit():
    """K > D: no linear law places K poles, so there are no linear starts and the design is the
    paper's (SN start, then training) instead of an error; the SL baseline still refuses."""
    plant = _position_only_oscillator()
    Y, U = plant.random_control_data(20, 100, seed=0)
    assert linear_candidates(Y, U, POLES, 0, DesignOptions()) == {}
    # K <= D keeps its starts.
    assert "sl" in linear_candidates(Y, U, POLES[:0].tolist() + [0.9], 0, DesignOptions())
    for method in ("koopman", "pathwise"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = design_pole_placement(plant, POLES, method=method, seed=0,
                                      **dict(TINY, pathwise_steps=4, pathwise_eval_every=2))
        assert c.info["init"] == "sn"
        assert c.F.shape == (1, 2)
        assert np.isfinite(c.evaluate(n_runs=4, seed=1))
    with pytest.raises(ValueError, match="1-dimensional model"):
        design_pole_placement(plant, POLES, method="sl", seed=0, **TINY)


def _summed_sensor_oscillator():
    # y = (x1, x2, x1 + x2): three measurements of two states.
    return _oscillator(lambda x: [x[0], x[1], x[0] + x[1]], "summed-sensor")


def test_redundant_measurements_give_linear_starts_in_their_excited_coordinates():
    """A summed third sensor excites two directions only: the linear starts are fitted in those
    (named [pc2]) and are laws u = -k_z P y; the full three-dimensional model places a pole on a
    noise mode and its start is an order of magnitude worse on the same runs."""
    from koopman_place.engine import evaluate_policies
    from koopman_place.initialisation import measurement_subspace
    plant = _summed_sensor_oscillator()
    Y, U = plant.random_control_data(100, 200, seed=0)
    P = measurement_subspace(Y)
    assert P.shape == (2, 3)
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    assert np.linalg.matrix_rank(P @ C) == 2
    for make in (systems.vanderpol, systems.rossler, systems.coupled_oscillators):
        assert measurement_subspace(make().random_control_data(20, 100, seed=0)[0]) is None
    opts = DesignOptions(init_gain_scales=(1.0,))
    cands = linear_candidates(Y, U, POLES, 0, opts)
    assert set(cands) == {"sl[pc2]", "local(0.25)[pc2]", "local(0.5)[pc2]", "local(1)[pc2]"}
    A, B = fit_linear_model(Y @ P.T, U)
    k_z = np.real(np.asarray(control.acker(A, B, POLES))).reshape(1, -1)
    y = np.random.default_rng(1).uniform(-2, 2, (7, 3))
    np.testing.assert_allclose(_law(cands["sl[pc2]"], POLES, y), -(y @ P.T) @ k_z.T, atol=1e-8)
    # extra_poles fixes the model at D = 3 dimensions: the old, full starts.
    full = linear_candidates(Y, U, POLES, 0, DesignOptions(init_gain_scales=(1.0,),
                                                           extra_poles=[0.45]))
    assert "sl" in full and not any("[" in name for name in full)

    def error(cand):
        pol = KoopmanPolicy(*cand, POLES[None], max_cond=1e8)
        return float(evaluate_policies(plant, pol, POLES, n_runs=20, seed=5).mean())

    assert error(cands["sl[pc2]"]) < 0.3 * error(full["sl"])
    # init="sl" keeps the reduced least-squares start.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = design_pole_placement(plant, POLES, seed=0, init="sl", **TINY)
    assert c.info["init"] == "sl[pc2]"


def test_bound_clipped_transitions_are_left_out_of_the_local_fits():
    """An inverted pendulum under random controls spends most of its data clipped at its state
    bounds; leaving those transitions out of the kernel-weighted fits gives local starts that
    place the poles far better. Data of the paper's plants never reach the share (None)."""
    from koopman_place.engine import evaluate_policies
    from koopman_place.initialisation import BOUND_SHARE, off_bound_transitions
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    plant = systems.ControlSystem(states=x, inputs=u,
                                  rhs=ca.vertcat(x[1], 9.81 * ca.sin(x[0]) - 0.2 * x[1] + 5 * u),
                                  state_bounds=(-3, 3), input_bounds=(-3, 3),
                                  initial_state=(-0.5, 0.5), name="inverted pendulum")
    # Hand case: a sample at a bound drops both transitions it belongs to.
    Y = np.zeros((1, 5, 2))
    Y[0, 2, 1] = 3.0
    np.testing.assert_array_equal(off_bound_transitions(Y, plant.state_bounds, 0.01, share=0.0),
                                  [[True, False, False, True]])
    assert off_bound_transitions(Y, plant.state_bounds, 0.01, share=0.5) is None
    Y, U = plant.random_control_data(100, 200, seed=0)
    keep = off_bound_transitions(Y, plant.state_bounds, plant.noise_std)
    assert keep.shape == (100, 199) and 1 - keep.mean() > 0.5
    poles = np.array([0.92 * np.exp(0.2j), 0.92 * np.exp(-0.2j)])
    opts = DesignOptions(init_gain_scales=(1.0,))

    def best(cands):
        return min(float(evaluate_policies(plant, KoopmanPolicy(*c, poles[None], max_cond=1e8),
                                           poles, n_runs=20, seed=5).mean())
                   for c in cands.values())

    with_all = linear_candidates(Y, U, poles, 0, opts)
    off_bounds = linear_candidates(Y, U, poles, 0, opts, keep=keep)
    np.testing.assert_array_equal(off_bounds["sl"][1], with_all["sl"][1])   # SL keeps all data
    assert best(off_bounds) < 0.5 * best(with_all)
    for make in (systems.vanderpol, systems.duffing, systems.rossler):
        p = make()
        Yp, _ = p.random_control_data(30, 200, seed=0)
        assert off_bound_transitions(Yp, p.state_bounds, p.noise_std) is None
        k = off_bound_transitions(Yp, p.state_bounds, p.noise_std, share=0.0)
        assert k is None or 1 - k.mean() < BOUND_SHARE / 2
