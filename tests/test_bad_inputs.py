"""Bad and edge inputs: each is refused at the public boundary with a ValueError or TypeError
(or a subclass) whose message names the argument, or is accepted and works.

Every case asserts the exception type and a pattern naming the argument.
"""

import io
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
import warnings

import casadi as ca
import numpy as np
import pytest

import koopman_place as kp
import systems
from koopman_place import DesignOptions, cli
from koopman_place.experiments import read_records, run_sweep, store
from koopman_place.simulator import FastSimulator
from systems import SimulationError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLES = [0.9, 0.8]
TINY = {"n_sequences": 5, "T": 50}


def _dead_pid():
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True, check=True).stdout)


@pytest.fixture(scope="module")
def plant():
    return systems.vanderpol()


@pytest.fixture(scope="module")
def ctrl(plant):
    return kp.design_pole_placement(plant, POLES, method="sl", **TINY)


def _scalar_plant(rhs, **kw):
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    kw = {"state_bounds": (-10, 10), "input_bounds": (-1, 1), "initial_state": (-1, 1), **kw}
    return systems.ControlSystem(x, u, rhs(x, u), **kw)


# ------------------------------------------------------------------ options

OPTION_CASES = [
    # (options, exception, pattern naming the argument)
    ({"pretrain_epochs": 0}, ValueError, "pretrain_epochs"),
    ({"score": "autograd"}, ValueError, "score"),
    ({"sn_kernel": "fortran"}, ValueError, "sn_kernel"),
    ({"horizon": 0}, ValueError, "horizon"),
    ({"sn_batch_size": 0}, ValueError, "sn_batch_size"),
    ({"hidden": 0}, ValueError, "hidden"),
    ({"hidden": 2.5}, TypeError, "hidden"),
    ({"hidden": True}, TypeError, "hidden"),
    ({"max_epochs": -1}, ValueError, "max_epochs"),
    ({"max_epochs": 10.0}, TypeError, "max_epochs"),
    ({"batch_size": 1}, ValueError, "batch_size"),
    ({"batch_size": "10"}, TypeError, "batch_size"),
    ({"T": 5, "delay": 5}, ValueError, "delay"),
    ({"T": 1}, ValueError, "T"),
    ({"delay": 0}, ValueError, "delay"),
    ({"n_validation": 0}, ValueError, "n_validation"),
    ({"eval_every": 0}, ValueError, "eval_every"),
    ({"patience": -1}, ValueError, "patience"),
    ({"pretrain_patience": 0}, ValueError, "pretrain_patience"),
    ({"n_sequences": 1}, ValueError, "n_sequences"),
    ({"max_cond": 0.5}, ValueError, "max_cond"),
    ({"max_cond": "big"}, TypeError, "max_cond"),
    ({"lr": "1e-3"}, TypeError, "lr"),
    ({"lr": 0.0}, ValueError, "lr"),
    ({"lr": float("nan")}, ValueError, "lr"),
    ({"gamma": "0.99"}, TypeError, "gamma"),
    ({"gamma": 1.5}, ValueError, "gamma"),
    ({"gamma": 0.0}, ValueError, "gamma"),
    ({"sigma": "1"}, TypeError, "sigma"),
    ({"sigma": 0.0}, ValueError, "sigma"),
    ({"sigma": -1.0}, ValueError, "sigma"),
    ({"sigma": float("inf")}, ValueError, "sigma"),
    ({"loss_weights": (1.0, 1.0)}, ValueError, "loss_weights"),
    ({"loss_weights": (1.0, -1.0, 1.0)}, ValueError, "loss_weights"),
    ({"loss_weights": (0.0, 0.0, 0.0)}, ValueError, "loss_weights"),
    ({"loss_weights": (1.0, float("nan"), 1.0)}, ValueError, r"loss_weights\[1\]"),
    ({"loss_weights": "111"}, TypeError, "loss_weights"),
    ({"loss_weights": (1.0, "a", 1.0)}, TypeError, r"loss_weights\[1\]"),
    ({"rl_hidden": (8, 0)}, ValueError, r"rl_hidden\[1\]"),
    ({"rl_hidden": (8, 2.5)}, TypeError, r"rl_hidden\[1\]"),
    ({"rl_hidden": 8}, TypeError, "rl_hidden"),
    ({"extra_poles": [0.5j]}, ValueError, "extra_poles"),
    ({"extra_poles": ["a"]}, TypeError, "extra_poles"),
    ({"data_integrator": "euler"}, ValueError, "data_integrator"),
    ({"operating_point": "middle"}, ValueError, "operating_point"),
    ({"operating_point": 3.0}, TypeError, "operating_point"),
    ({"operating_point": ([0, np.nan], [0])}, ValueError, "operating_point"),
    ({"progress": "yes"}, TypeError, "progress"),
    ({"callback": 3}, TypeError, "callback"),
    ({"no_such_option": 1}, TypeError, "no_such_option"),
]


@pytest.mark.parametrize("options, exc, pattern", OPTION_CASES,
                         ids=[next(iter(c[0])) + "=" + repr(next(iter(c[0].values())))[:20]
                              for c in OPTION_CASES])
def test_bad_option_refused_before_any_work(plant, options, exc, pattern):
    with pytest.raises(exc, match=pattern):
        DesignOptions.from_kwargs(**options)
    # design_many validates the options before generating data or fitting anything.
    with pytest.raises(exc, match=pattern):
        kp.design_pole_placement(plant, POLES, method="sn", **options)


@pytest.mark.parametrize("args, exc, pattern", [
    (("vanderpol", POLES), TypeError, "system"),
    ((None, POLES), TypeError, "system"),
    (("plant", "abc"), TypeError, "poles"),
    (("plant", [0.5j]), ValueError, "poles"),
    (("plant", [np.nan, 0.5]), ValueError, "poles"),
    (("plant", []), ValueError, "poles"),
    (("plant", POLES, "bogus"), ValueError, "method"),
    (("plant", POLES, 3), (TypeError, ValueError), "method"),
])
def test_bad_design_arguments(plant, args, exc, pattern):
    args = tuple(plant if a == "plant" else a for a in args[:1]) + args[1:]
    with pytest.raises(exc, match=pattern):
        kp.design_pole_placement(*args, **TINY)


@pytest.mark.parametrize("jobs, exc, pattern", [([], ValueError, "jobs"), (3, TypeError, "jobs"),
                                                ([(POLES,)], ValueError, "jobs"),
                                                ([(POLES, 0), ([0.9], 1)], ValueError, "poles")])
def test_bad_jobs(plant, jobs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        kp.design_many(plant, jobs, "sl", **TINY)


def test_good_edge_options_are_accepted():
    o = DesignOptions(max_epochs=0, patience=0, loss_weights=(1, 0, 0), sigma=[0.5],
                      max_cond=float("inf"), progress=None, callback=print)
    assert o.loss_weights == (1.0, 0.0, 0.0) and isinstance(o.max_epochs, int)


@pytest.mark.parametrize("seed, exc", [(-1, ValueError), (2**63, ValueError), (True, TypeError),
                                       (1.5, TypeError), ("0", TypeError)])
def test_bad_seed(plant, seed, exc):
    with pytest.raises(exc, match="seed"):
        kp.design_pole_placement(plant, POLES, method="sl", seed=seed, **TINY)


def test_largest_seed_is_accepted(plant):
    ctrl = kp.design_pole_placement(plant, POLES, method="sl", seed=2**63 - 1, **TINY)
    assert ctrl.F.shape == (1, 2)


# ------------------------------------------------------------------ plants

def _x():
    return ca.SX.sym("x", 2)


PLANT_CASES = [
    ({"states": [1, 2]}, TypeError, "states"),
    ({"states": "x"}, TypeError, "states"),
    ({"inputs": ca.SX.sym("u", 1) * 2}, TypeError, "inputs"),
    ({"rhs": ca.SX.sym("x", 3)}, ValueError, "rhs"),
    ({"rhs": "x + u"}, TypeError, "rhs"),
    ({"output": "y"}, TypeError, "output"),
    ({"output": 3}, TypeError, "output"),
    ({"output": []}, ValueError, "output"),
    ({"dt": 0.0}, ValueError, "dt"),
    ({"dt": -0.1}, ValueError, "dt"),
    ({"dt": "0.1"}, TypeError, "dt"),
    ({"noise_std": -1.0}, ValueError, "noise_std"),
    ({"rk4_substeps": 0}, ValueError, "rk4_substeps"),
    ({"rk4_substeps": True}, ValueError, "rk4_substeps"),
    ({"state_bounds": (1, -1)}, ValueError, "state_bounds"),
    ({"input_bounds": 3.0}, TypeError, "input_bounds"),
    ({"initial_state": (-20, 20)}, ValueError, "initial_state"),
    ({"initial_state": ((-1, -1), (1, 11))}, ValueError, "initial_state"),
    ({"integrator_options": "tight"}, TypeError, "integrator_options"),
]


@pytest.mark.parametrize("change, exc, pattern", PLANT_CASES,
                         ids=[f"{next(iter(c[0]))}-{i}" for i, c in enumerate(PLANT_CASES)])
def test_bad_plant_refused(change, exc, pattern):
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    kw = {"states": x, "inputs": u, "rhs": ca.vertcat(x[1], -x[0] + u), "state_bounds": (-10, 10),
              "input_bounds": (-1, 1), "initial_state": (-1, 1)}
    kw.update(change)
    with pytest.raises(exc, match=pattern):
        systems.ControlSystem(**kw)


def test_output_as_list_is_stacked():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    p = systems.ControlSystem(x, u, ca.vertcat(x[1], -x[0] + u), output=[x[0], x[0] * x[1]],
                              state_bounds=(-10, 10), input_bounds=(-1, 1), initial_state=(-1, 1))
    assert p.n_outputs == 2
    np.testing.assert_allclose(p.measure(np.array([[2.0, 3.0]]), noise=False), [[2.0, 6.0]])


@pytest.mark.parametrize("rhs", [lambda x, u: -x, lambda x, u: -x + 0 * u,
                                 lambda x, u: -x + u - u])
def test_input_without_effect_refused_at_design(rhs):
    p = _scalar_plant(rhs)
    assert p.input_has_no_effect()
    Y, _ = p.random_control_data(n_sequences=2, T=10)      # still simulates
    assert np.isfinite(Y).all()
    with pytest.raises(kp.ControllabilityError, match="the input has no effect on the dynamics"):
        kp.design_pole_placement(p, [0.9], method="sl", **TINY)
    assert issubclass(kp.ControllabilityError, ValueError)


def test_input_with_state_dependent_effect_is_accepted():
    assert not _scalar_plant(lambda x, u: -x + x * u).input_has_no_effect()


def test_zero_width_input_bounds_refused_for_design():
    p = _scalar_plant(lambda x, u: -x + u, input_bounds=(0, 0))
    with pytest.raises(ValueError, match="input_bounds"):
        kp.design_pole_placement(p, [0.9], method="sl", **TINY)


def test_unbounded_input_refused_for_design():
    p = _scalar_plant(lambda x, u: -x + u, input_bounds=None)
    with pytest.raises(ValueError, match="input bounds"):
        kp.design_pole_placement(p, [0.9], method="sl", **TINY)


@pytest.mark.parametrize("x0, pattern", [([[11.0, 0.0]], "x0"), ([[0.0, np.nan]], "x0"),
                                         ([[0.0, 0.0, 0.0]], "x0"), ("a", "x0"),
                                         (np.zeros((0, 2)), "x0")])
def test_bad_x0_for_plant_simulate(plant, x0, pattern):
    with pytest.raises((ValueError, TypeError), match=pattern):
        plant.simulate(x0, np.zeros((1, 5, 1)))


def test_x0_beyond_bounds_refused_everywhere(plant, ctrl):
    x0 = np.array([[0.0, 10.5]])
    with pytest.raises(ValueError, match=r"x0.*outside the state bounds"):
        plant.rollout(lambda y: np.zeros((1, 1)), x0, T=5)
    with pytest.raises(ValueError, match="x0"):
        ctrl.simulate(x0, T=10)
    with pytest.raises(ValueError, match="x0"):
        ctrl.simulate(x0, T=10, integrator="cvodes")


# ---------------------------------------------------- non-finite simulations

def _diverging():
    return _scalar_plant(lambda x, u: 1e3 * x**5 + u)


def _nan_rhs():
    return _scalar_plant(lambda x, u: ca.sqrt(x) + u)


@pytest.mark.parametrize("make", [_diverging, _nan_rhs], ids=["diverging", "nan"])
@pytest.mark.parametrize("backend", ["compiled", "vm"])
def test_fast_path_reports_run_and_step(make, backend, monkeypatch):
    if backend == "vm":
        monkeypatch.setenv("KOOPMAN_PLACE_NO_COMPILE", "1")
    sim = FastSimulator(make())
    x0 = np.array([[0.1], [-0.1], [2.0]]) if make is _diverging else np.array([[0.5], [-0.5], [1]])
    with pytest.raises(SimulationError, match=r"run 1|run 2") as info:
        sim.open_loop(x0, np.zeros((3, 9, 1)))
    assert "step" in str(info.value) and info.value.step is not None
    assert info.value.run == (2 if make is _diverging else 1)
    with pytest.raises(SimulationError, match="run"):
        sim.step(x0, np.zeros((3, 1)))


def test_fast_closed_loop_reports_run_and_step():
    sim = FastSimulator(_diverging(), layer_sizes=(1, 2, 1))
    theta = np.zeros((1, sim.n_theta))
    with pytest.raises(SimulationError, match=r"run 1 went non-finite at step \d+") as info:
        sim.closed_loop(np.array([[0.1], [3.0]]), theta, T=20)
    assert info.value.run == 1


@pytest.mark.parametrize("make", [_diverging, _nan_rhs], ids=["diverging", "nan"])
def test_cvodes_failure_is_a_simulation_error(make):
    p = make()
    x0 = np.array([[0.1], [2.0]]) if make is _diverging else np.array([[0.5], [-0.5]])
    with pytest.raises(SimulationError, match=r"step 0.* run 1") as info:
        p.simulate(x0, np.zeros((2, 9, 1)))
    assert isinstance(info.value, RuntimeError) and (info.value.run, info.value.step) == (1, 0)


def test_finite_runs_still_clip_to_the_state_bound():
    p = _scalar_plant(lambda x, u: 5.0 + u, state_bounds=(-1, 1), initial_state=(-1, 1))
    X = FastSimulator(p).open_loop(np.array([[0.0]]), np.zeros((1, 20, 1)))
    assert X.max() == 1.0


# ------------------------------------------------------------- controller

CONTROLLER_CASES = [
    ("evaluate", {"n_runs": 0}, ValueError, "n_runs"),
    ("evaluate", {"n_runs": -3}, ValueError, "n_runs"),
    ("evaluate", {"n_runs": 2.0}, TypeError, "n_runs"),
    ("evaluate", {"n_runs": True}, TypeError, "n_runs"),
    ("evaluate", {"integrator": "bogus"}, ValueError, "integrator"),
    ("evaluate", {"integrator": None}, ValueError, "integrator"),
    ("evaluate", {"seed": -1}, ValueError, "seed"),
    ("evaluate", {"seed": "a"}, TypeError, "seed"),
    ("evaluate", {"T": 0}, ValueError, "T"),
    ("evaluate", {"T": 4}, ValueError, "T"),
    ("evaluate", {"T": 6}, ValueError, "T"),
    ("evaluate", {"T": 20.5}, TypeError, "T"),
    ("simulate", {"T": 1}, ValueError, "T"),
    ("simulate", {"T": "10"}, TypeError, "T"),
    ("simulate", {"n_runs": 0}, ValueError, "n_runs"),
    ("simulate", {"x0": 0}, ValueError, "x0"),
    ("simulate", {"x0": True}, TypeError, "x0"),
    ("simulate", {"x0": np.zeros((2, 2)), "n_runs": 3}, ValueError, "n_runs"),
    ("simulate", {"integrator": "rk45"}, ValueError, "integrator"),
    ("simulate", {"noise": "yes"}, TypeError, "noise"),
    ("simulate", {"seed": 1.5}, TypeError, "seed"),
    ("eigvals", {"n_runs": 0}, ValueError, "n_runs"),
    ("eigvals", {"T": 3}, ValueError, "T"),
    ("eigvals", {"seed": -5}, ValueError, "seed"),
]


@pytest.mark.parametrize("fn, kwargs, exc, pattern", CONTROLLER_CASES,
                         ids=[f"{c[0]}-{next(iter(c[1]))}-{i}" for i, c in enumerate(CONTROLLER_CASES)])
def test_bad_controller_call(ctrl, fn, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        getattr(ctrl, fn)(**kwargs)


def test_good_controller_edge_calls(ctrl):
    assert np.isfinite(ctrl.evaluate(n_runs=1, T=7))
    assert ctrl.simulate(n_runs=2, T=2)[0].shape == (2, 2, 2)


# --------------------------------------------------------- unstable targets

def test_unstable_target_warns(plant):
    with pytest.warns(UserWarning, match="unstable target"):
        kp.design_pole_placement(plant, [1.05, 0.8], method="sl", **TINY)
    with pytest.warns(UserWarning, match="unstable target"):
        kp.poles_from_spec(magnitude=1.2, angle=0.1)
    with pytest.warns(UserWarning, match="unstable target"):
        kp.poles_from_spec(s_poles=[0.5 + 1j, 0.5 - 1j], dt=0.1)


def test_stable_and_unit_circle_targets_do_not_warn(plant):
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        kp.poles_from_spec(magnitude=1.0, angle=0.2)
        kp.design_pole_placement(plant, [1.0, 1.0], method="sl", **TINY)


def test_unstable_target_is_documented():
    assert "unit circle" in kp.design_pole_placement.__doc__
    with open(os.path.join(ROOT, "README.md")) as fh:
        assert "unstable target" in fh.read()


# -------------------------------------------------------------- persistence

@pytest.fixture(scope="module")
def saved(ctrl, tmp_path_factory):
    folder = tmp_path_factory.mktemp("files")
    path = folder / "c.npz"
    ctrl.save(str(path))
    return folder, path


def _npz_with_meta(saved, change):
    path = saved[1]
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta = change(meta)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy_bytes():
    buf = io.BytesIO()
    np.save(buf, np.arange(3))
    return buf.getvalue()


def _no_meta():
    buf = io.BytesIO()
    np.savez(buf, a=np.arange(3))
    return buf.getvalue()


def _set(key, value):
    def change(meta):
        meta[key] = value
        return meta
    return change


def _drop(key):
    def change(meta):
        del meta[key]
        return meta
    return change


def _garbage_rhs(meta):
    meta["plant"]["rhs"] = "not a serialised function"
    meta["plant"].pop("variant", None)
    return meta


FILE_CASES = {
    "empty": lambda s: b"",
    "truncated": lambda s: s[1].read_bytes()[: len(s[1].read_bytes()) // 2],
    "random": lambda s: np.random.default_rng(0).bytes(2000),
    "text": lambda s: b"hello, I am not a controller\n",
    "npy": lambda s: _npy_bytes(),
    "no-meta": lambda s: _no_meta(),
    "meta-list": lambda s: _npz_with_meta(s, lambda m: []),
    "format-99": lambda s: _npz_with_meta(s, _set("format", 99)),
    "format-true": lambda s: _npz_with_meta(s, _set("format", True)),
    "format-str": lambda s: _npz_with_meta(s, _set("format", "2")),
    "no-format": lambda s: _npz_with_meta(s, _drop("format")),
    "no-policy": lambda s: _npz_with_meta(s, _drop("policy")),
    "no-plant": lambda s: _npz_with_meta(s, _drop("plant")),
    "bad-poles": lambda s: _npz_with_meta(s, _set("poles", "x")),
    "bad-options": lambda s: _npz_with_meta(s, _set("options", {"horizon": 0})),
    "garbage-equations": lambda s: _npz_with_meta(s, _garbage_rhs),
}


@pytest.mark.parametrize("case", list(FILE_CASES))
def test_damaged_file_names_the_file(saved, case):
    folder = saved[0]
    bad = folder / f"bad-{case}.npz"
    bad.write_bytes(FILE_CASES[case](saved))
    with pytest.raises(ValueError, match=f"bad-{case}.npz"):
        kp.load_controller(str(bad))


@pytest.mark.parametrize("path, exc, pattern", [(3, TypeError, "path"),
                                                ("/no/such/file.npz", ValueError, "does not exist"),
                                                (".", ValueError, "not a file")])
def test_bad_path(path, exc, pattern):
    with pytest.raises(exc, match=pattern):
        kp.load_controller(path)


@pytest.mark.parametrize("plant_arg, exc, pattern", [
    ("vanderpol", TypeError, "plant"), (3, TypeError, "plant"),
    (systems.rossler(), ValueError, "n_states")])
def test_wrong_plant_on_load(saved, plant_arg, exc, pattern):
    with pytest.raises(exc, match=pattern):
        kp.load_controller(str(saved[1]), plant=plant_arg)


def _assert_same_plant(a, b):
    assert (a.name, a.dt, a.noise_std, a.rk4_substeps) == (b.name, b.dt, b.noise_std, b.rk4_substeps)
    assert a.integrator_options == b.integrator_options
    for attr in ("state_bounds", "input_bounds", "initial_state"):
        for u, v in zip(getattr(a, attr), getattr(b, attr)):
            np.testing.assert_array_equal(u, v)


def test_customised_paper_plant_round_trips(tmp_path):
    p = systems.vanderpol(initial_state=((-1, -0.5), (1, 0.5)), rk4_substeps=7, noise_std=0.02,
                          integrator_options={"abstol": 1e-10, "reltol": 1e-10})
    c = kp.design_pole_placement(p, POLES, method="sl", **TINY)
    c.save(str(tmp_path / "c.npz"))
    back = kp.load_controller(str(tmp_path / "c.npz"))
    _assert_same_plant(p, back.plant)
    np.testing.assert_array_equal(c.evaluate(n_runs=3, per_run=True),
                                  back.evaluate(n_runs=3, per_run=True))


def test_user_defined_plant_with_output_round_trips(tmp_path):
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    p = systems.ControlSystem(x, u, ca.vertcat(x[1], -ca.sin(x[0]) - 0.3 * x[1] + u),
                              output=[x[0], 0.5 * x[1]], state_bounds=((-6, -8), (6, 8)),
                              input_bounds=(-2, 2), initial_state=((-1, -1), (1, 1)), dt=0.05,
                              noise_std=0.005, rk4_substeps=4, name="my_pendulum",
                              integrator_options={"abstol": 1e-11})
    c = kp.design_pole_placement(p, POLES, method="sl", **TINY)
    c.save(str(tmp_path / "u.npz"))
    back = kp.load_controller(str(tmp_path / "u.npz"))
    _assert_same_plant(p, back.plant)
    np.testing.assert_array_equal(c.evaluate(n_runs=3, per_run=True),
                                  back.evaluate(n_runs=3, per_run=True))
    np.testing.assert_allclose(back.plant.measure(np.array([[1.0, 2.0]]), noise=False), [[1.0, 1.0]])


# ------------------------------------------------------------------ sweeps

GOOD = {"id": "r1", "status": "ok", "system": "vanderpol", "method": "sl", "seed": 0,
        "target": {"abs": 1.0, "arg": 0.1}, "mae": 0.1, "mae_runs": [0.1]}

RECORD_CASES = {
    "list": [],
    "stub-ok": {"id": "r1", "status": "ok"},
    "ok-without-mae": {**GOOD, "mae": None},
    "ok-mae-string": {**GOOD, "mae": "0.1"},
    "ok-mae-bool": {**GOOD, "mae": True},
    "ok-empty-runs": {**GOOD, "mae_runs": []},
    "bad-status": {**GOOD, "status": "running"},
    "wrong-id": {**GOOD, "id": "someone-else"},
    "seed-bool": {**GOOD, "seed": True},
    "no-target": {k: v for k, v in GOOD.items() if k != "target"},
    "not-json": "{\"id\": ",
}


@pytest.mark.parametrize("case", list(RECORD_CASES))
def test_damaged_record_is_reported_and_not_counted(tmp_path, case):
    runs = tmp_path / "runs"
    runs.mkdir()
    rec = RECORD_CASES[case]
    (runs / "r1.json").write_text(rec if isinstance(rec, str) else json.dumps(rec))
    with pytest.warns(RuntimeWarning, match=r"r1\.json.*redone"):
        assert read_records(str(tmp_path)) == []
    (runs / "r1.json").write_text(json.dumps(GOOD))
    assert read_records(str(tmp_path)) == [GOOD]


def test_table_survives_damaged_records(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "a.json").write_text("[]")
    (runs / "b.json").write_text(json.dumps({"id": "b", "status": "ok"}))
    with pytest.warns(RuntimeWarning, match="a.json"):
        assert cli.main(["table", str(tmp_path), "--no-summary"]) == 0


@pytest.mark.parametrize("kwargs, exc, pattern", [
    ({"n_eval_runs": 0}, ValueError, "n_eval_runs"),
    ({"n_seeds": 0}, ValueError, "n_seeds"),
    ({"n_seeds": 1.5}, TypeError, "n_seeds"),
    ({"workers": 0}, ValueError, "workers"),
    ({"seeds_per_unit": 0}, ValueError, "seeds_per_unit"),
    ({"targets": [(float("nan"), 0.1)]}, ValueError, "targets"),
    ({"targets": [(0.0, 0.1)]}, ValueError, "targets"),
    ({"targets": [("a", "b")]}, TypeError, "targets"),
    ({"options": {"horizon": 0}}, ValueError, "horizon"),
    ({"engine": "slurm"}, ValueError, "engine"),
    ({"save_seed": -1}, ValueError, "save_seed"),
])
def test_bad_sweep_argument(tmp_path, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        run_sweep(str(tmp_path / "out"), "smoke", systems=["duffing"], methods=["sl"],
                  progress=False, log=False, **kwargs)
    assert not (tmp_path / "out" / "runs").exists() or not os.listdir(tmp_path / "out" / "runs")


@pytest.mark.parametrize("argv, pattern", [
    (["--eval-runs", "0"], "--eval-runs"), (["--seeds", "0"], "--seeds"),
    (["--workers", "0"], "--workers"), (["--seeds-per-unit", "-1"], "--seeds-per-unit"),
    (["--seeds", "two"], "--seeds"), (["--targets", "nan:0.1"], "--targets"),
    (["--targets", "0.9:inf"], "--targets"), (["--targets", "0:0.1"], "--targets")])
def test_bad_cli_argument(argv, pattern, capsys):
    with pytest.raises(SystemExit) as info:
        cli.build_parser().parse_args(["reproduce", *argv])
    assert info.value.code == 2
    assert pattern in capsys.readouterr().err


def test_cli_bad_setting_is_reported(tmp_path, capsys):
    code = cli.main(["reproduce", "--profile", "smoke", "--set", "horizon=0", "--out",
                     str(tmp_path), "--quiet", "--no-figures"])
    assert code == 2 and "horizon" in capsys.readouterr().err


# ------------------------------------------------------------------- claims

def test_claims_are_exclusive_and_stale_ones_are_taken_over(tmp_path):
    out = str(tmp_path)
    assert store.claim_run(out, "a") and store.claim_run(out, "a")     # ours: idempotent
    path = tmp_path / "claims" / "b.claim"
    path.parent.mkdir(exist_ok=True)
    live = {"pid": os.getppid(), "host": socket.gethostname(), "host_tag": store._host_tag(),
            "time": 0.0}
    path.write_text(json.dumps(live))
    assert not store.claim_run(out, "b")                               # a live process holds it
    path.write_text(json.dumps({**live, "pid": _dead_pid()}))
    assert store.claim_run(out, "b")                                   # dead: taken over
    assert json.loads(path.read_text())["pid"] == os.getpid()
    other = {"pid": 1, "host": "elsewhere", "host_tag": "00000000"}
    path.write_text(json.dumps({**other, "time": time.time()}))
    assert not store.claim_run(out, "b")                               # fresh, other host
    path.write_text(json.dumps({**other, "time": 0.0}))
    assert store.claim_run(out, "b")                                   # timed out
    store.release_claim(out, "b")
    assert not path.exists()


_CONCURRENT = textwrap.dedent("""
    import json, os, sys, time
    sys.path.insert(0, {root!r})
    from koopman_place.experiments import run_sweep
    out, me = sys.argv[1], sys.argv[2]
    open(os.path.join(out, "ready-" + me), "w").close()
    while not os.path.exists(os.path.join(out, "go")):
        time.sleep(0.02)
    rep = run_sweep(out, "smoke", systems=["duffing"], methods=["sl"], n_seeds=4,
                    seeds_per_unit=1, workers=1, progress=False, log=False)
    print(json.dumps(dict(n_ok=rep.n_ok, n_failed=rep.n_failed, n_skipped=rep.n_skipped,
                          n_elsewhere=rep.n_elsewhere, n_planned=rep.n_planned)))
""")


def test_two_concurrent_sweeps_share_the_work(tmp_path):
    out = tmp_path / "res"
    out.mkdir()
    # A session of a killed sweep, still "running": the next sweep marks it dead.
    manifest = {"sessions": [{"session_id": "old", "status": "running", "pid": _dead_pid(),
                              "host": socket.gethostname(), "host_tag": store._host_tag()}]}
    (out / "sweep.json").write_text(json.dumps(manifest))
    assert store.read_manifest(str(out))["sessions"][0]["status"] == "dead"
    script = tmp_path / "sweep_one.py"
    script.write_text(_CONCURRENT.format(root=ROOT))
    env = {**os.environ, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, str(script), str(out), str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for _ in range(2400):          # a hang guard (about 2 minutes), not a speed test
        if all((out / f"ready-{i}").exists() for i in range(2)):
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"the two sweeps never got ready: {[p.poll() for p in procs]}")
    (out / "go").touch()
    reports = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-3000:]
        reports.append(json.loads(stdout.strip().splitlines()[-1]))
    n_planned = reports[0]["n_planned"]
    assert n_planned == 4 * 6
    # Every run done exactly once: the two sweeps' own runs add up, and the log has one line each.
    assert sum(r["n_ok"] + r["n_failed"] for r in reports) == n_planned, reports
    for r in reports:
        assert r["n_ok"] + r["n_failed"] + r["n_skipped"] + r["n_elsewhere"] == n_planned, reports
    with open(out / "sweep.log") as fh:
        lines = [ln.split(" ", 1)[1] for ln in fh if ln.strip()]
    assert len(lines) == len(set(lines)) == n_planned
    assert len(read_records(str(out))) == n_planned
    assert all(r["n_ok"] > 0 for r in reports), reports        # both did some of the work
    assert not os.listdir(out / "claims")                        # every claim released
    with open(out / "sweep.json") as fh:
        sessions = json.load(fh)["sessions"]
    assert sessions[0]["status"] == "dead"
    assert sorted(s["status"] for s in sessions[1:]) == ["complete", "complete"]
