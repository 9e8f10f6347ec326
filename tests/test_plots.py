"""State-space views, pole maps, root loci and response plots of designed controllers (headless)."""

import matplotlib

matplotlib.use("Agg")

import control  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import systems  # noqa: E402
from koopman_place import design_pole_placement  # noqa: E402
from koopman_place.plots import (PoleMapData, RootLocusData, _match_to_targets,  # noqa: E402
                                 pole_map, pole_map_plot, pzmap, response_plot, rlocus,
                                 root_locus, root_locus_map, root_locus_plot)
from koopman_place.specs import poles_from_spec  # noqa: E402

torch.set_num_threads(1)

POLES = poles_from_spec(magnitude=0.96, angle=0.2)
SMALL = dict(n_sequences=20, pretrain_epochs=5)
N_RUNS = 12


@pytest.fixture(scope="module")
def vdp():
    return systems.vanderpol()


@pytest.fixture(scope="module")
def ctrls(vdp):
    return {
        "sl": design_pole_placement(vdp, POLES, method="sl", n_sequences=20),
        "sn": design_pole_placement(vdp, POLES, method="sn", **SMALL),
        "koopman": design_pole_placement(vdp, POLES, method="koopman", max_epochs=20,
                                         eval_every=10, **SMALL),
        "rl": design_pole_placement(vdp, POLES, method="rl", max_epochs=20, eval_every=10),
    }


@pytest.fixture(scope="module")
def rossler_sl():
    return design_pole_placement(systems.rossler(), POLES, method="sl", n_sequences=20)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _same_set(a, b, atol=1e-8):
    np.testing.assert_allclose(np.sort_complex(np.asarray(a)), np.sort_complex(np.asarray(b)),
                               rtol=0, atol=atol)


# ------------------------------------------------------- state-space views

@pytest.mark.parametrize("method", ["koopman", "sn", "sl"])
def test_statespace_views_carry_the_model_and_the_targets(ctrls, method):
    ctrl = ctrls[method]
    sys, cl = ctrl.to_statespace(), ctrl.closed_loop()
    assert sys.dt == cl.dt == ctrl.plant.dt
    _same_set(sys.poles(), np.linalg.eigvals(ctrl.A))
    _same_set(cl.poles(), POLES, atol=1e-6)


def test_sl_on_rossler_places_the_extra_pole(rossler_sl):
    extra = 0.5 * abs(POLES[0])
    assert rossler_sl.A.shape == (3, 3)
    _same_set(rossler_sl.closed_loop().poles(), np.append(POLES, extra), atol=1e-6)
    _same_set(rossler_sl.design_poles, np.append(POLES, extra), atol=1e-12)


def test_rl_has_no_state_space_view(ctrls):
    with pytest.raises(AttributeError, match="model"):
        ctrls["rl"].to_statespace()


# ---------------------------------------------------------------- pole map

@pytest.mark.parametrize("method", ["koopman", "sn", "sl"])
def test_pole_map_holds_the_four_sets(ctrls, method):
    ctrl = ctrls[method]
    data = pole_map(ctrl, n_runs=N_RUNS)
    assert isinstance(data, PoleMapData)
    _same_set(data.targets, POLES, atol=1e-15)
    _same_set(data.open_loop, np.linalg.eigvals(ctrl.A))
    _same_set(data.designed, POLES, atol=1e-6)
    assert data.measured.shape == (N_RUNS, ctrl.K)
    _same_set(data.measured.reshape(-1), ctrl.eigvals(n_runs=N_RUNS).reshape(-1), atol=0)
    assert data.measured_mean.shape == (ctrl.K,)
    assert data.measured_mean[1] == np.conj(data.measured_mean[0])
    assert data.mae == pytest.approx(ctrl.evaluate(n_runs=N_RUNS), rel=1e-12)


def test_pole_map_of_rl_has_targets_and_measurements_only(ctrls):
    data = pole_map(ctrls["rl"], n_runs=N_RUNS)
    assert data.open_loop is None and data.designed is None
    assert data.measured.shape == (N_RUNS, 2)
    assert np.all(np.isfinite(data.measured_mean))


def test_pole_map_of_sl_on_rossler_measures_the_target_count(rossler_sl):
    data = pole_map(rossler_sl, n_runs=5)
    assert data.designed.shape == (3,) and data.measured.shape == (5, 2)


def test_measured_rows_are_matched_to_the_targets():
    targets = np.array([0.9 + 0.2j, 0.9 - 0.2j, 0.5])
    rng = np.random.default_rng(0)
    rows = targets + 0.01 * (rng.normal(size=(20, 1)) + 1j * rng.normal(size=(20, 1))) * [1, 0, 0]
    rows[:, 1] = np.conj(rows[:, 0])
    shuffled = np.array([r[rng.permutation(3)] for r in rows])
    np.testing.assert_array_equal(_match_to_targets(shuffled, targets), rows)
    # Ties (two reals against a conjugate pair) resolve the same way every time.
    tied = _match_to_targets(np.array([[0.8, 0.95], [0.95, 0.8]], dtype=complex), targets[:2])
    np.testing.assert_array_equal(tied[0], tied[1])


def test_pole_map_rejects_bad_arguments(ctrls):
    with pytest.raises(TypeError, match="PolePlacementController"):
        pole_map(object())
    with pytest.raises(ValueError, match="n_runs"):
        pole_map(ctrls["sl"], n_runs=0)


# -------------------------------------------------------------- root locus

@pytest.mark.parametrize("method", ["koopman", "sn", "sl"])
def test_root_locus_at_unit_gain_is_the_design(ctrls, method):
    ctrl = ctrls[method]
    data = root_locus_map(ctrl)
    assert isinstance(data, RootLocusData)
    assert data.gains[data.design_index] == 1.0
    assert np.all(np.diff(data.gains) > 0)
    closed = np.linalg.eigvals(ctrl.A - ctrl.B @ ctrl.F)
    _same_set(data.at_design, closed, atol=1e-8)
    _same_set(data.at_design, POLES, atol=1e-6)
    _same_set(data.loci[0], np.linalg.eigvals(ctrl.A), atol=1e-8)       # gains start at 0
    k = data.gains[-1]
    _same_set(data.loci[-1], np.linalg.eigvals(ctrl.A - k * ctrl.B @ ctrl.F),
              atol=1e-6 * max(1.0, np.abs(data.loci[-1]).max()))


def test_root_locus_with_given_gains_adds_unit_gain(ctrls, rossler_sl):
    data = root_locus_map(ctrls["sl"], gains=[0.0, 0.5, 2.0])
    np.testing.assert_array_equal(data.gains, [0.0, 0.5, 1.0, 2.0])
    for row, k in zip(data.loci, data.gains):
        ctrl = ctrls["sl"]
        _same_set(row, np.linalg.eigvals(ctrl.A - k * ctrl.B @ ctrl.F))
    r3 = root_locus_map(rossler_sl, gains=np.linspace(0, 1.5, 3))     # 0, 0.75, 1.5 (+ 1)
    assert r3.loci.shape == (4, 3)
    _same_set(r3.at_design, rossler_sl.design_poles, atol=1e-6)


def test_root_locus_rejects_rl_and_bad_gains(ctrls):
    with pytest.raises(ValueError, match="model-free"):
        root_locus_map(ctrls["rl"])
    with pytest.raises(ValueError, match="gains"):
        root_locus_map(ctrls["sl"], gains=[[0.5, 1.0]])
    with pytest.raises(ValueError, match="gains"):
        root_locus_map(ctrls["sl"], gains=[0.5, np.nan])
    with pytest.raises(TypeError, match="gains"):
        root_locus_map(ctrls["sl"], gains=[0.5j])


# ----------------------------------------------------------------- drawing

@pytest.mark.parametrize("method", ["koopman", "rl"])
def test_pole_map_plot_runs_headless(ctrls, method):
    cplt = pzmap(ctrls[method], n_runs=N_RUNS)
    assert isinstance(cplt, control.ControlPlot)
    assert isinstance(cplt.figure, matplotlib.figure.Figure)
    assert cplt.axes.shape == (1, 1) and cplt.inset is not None
    expected = {"unit_circle", "measured", "targets", "measured_mean"}
    if method != "rl":
        expected |= {"open_loop", "designed"}
    assert set(cplt.lines) == expected
    x, y = cplt.lines["targets"][0].get_data()
    _same_set(np.asarray(x) + 1j * np.asarray(y), POLES, atol=1e-15)
    cplt.figure.canvas.draw()


def test_pole_map_plot_on_given_axes_with_grid(ctrls):
    fig, (a1, a2) = plt.subplots(1, 2)
    data = pole_map(ctrls["sl"], n_runs=N_RUNS)
    cplt = pole_map_plot(data, ax=a2, grid=True, zoom=False, legend=False)
    assert cplt.figure is fig and cplt.axes[0, 0] is a2 and cplt.inset is None
    assert data.plot(ax=a1).axes[0, 0] is a1
    fig.canvas.draw()


@pytest.mark.parametrize("method", ["koopman", "sl"])
def test_root_locus_plot_runs_headless(ctrls, method):
    cplt = rlocus(ctrls[method])
    assert isinstance(cplt, control.ControlPlot)
    assert len(cplt.lines["loci"]) == 2
    x, y = cplt.lines["designed"][0].get_data()
    _same_set(np.asarray(x) + 1j * np.asarray(y), POLES, atol=1e-6)
    cplt.figure.canvas.draw()
    assert root_locus is root_locus_plot is rlocus and pzmap is pole_map_plot


def test_root_locus_plot_with_grid_and_axes(ctrls, rossler_sl):
    fig, ax = plt.subplots()
    cplt = root_locus_plot(root_locus_map(rossler_sl), ax=ax, grid=True, zoom=False)
    assert cplt.axes[0, 0] is ax and len(cplt.lines["loci"]) == 3
    fig.canvas.draw()
    with pytest.raises(ValueError, match="model-free"):
        rlocus(ctrls["rl"])


def test_response_plot_runs_headless_in_seconds(ctrls, vdp):
    ctrl = ctrls["koopman"]
    cplt = response_plot(ctrl, n_runs=2, T=50)
    assert isinstance(cplt.figure, matplotlib.figure.Figure)
    assert cplt.axes.shape == (vdp.n_outputs + vdp.n_inputs, 1)
    t, Y, U = cplt.data
    assert Y.shape == (2, 50, 2) and U.shape == (2, 49, 1)
    np.testing.assert_allclose(t, np.arange(50) * vdp.dt)
    assert len(cplt.lines[0, 0]) == 2
    np.testing.assert_allclose(cplt.lines[0, 0][0].get_xdata(), t)
    assert cplt.axes[-1, 0].get_xlabel() == "time [s]"
    cplt.figure.canvas.draw()
    # Explicit initial states, noise-free, for an RL design too.
    x0 = np.array([[1.0, 0.0]])
    cplt = response_plot(ctrls["rl"], x0=x0, T=30, noise=False)
    np.testing.assert_allclose(cplt.data[1][0, 0], x0[0])


def test_plots_reject_non_controllers():
    with pytest.raises(TypeError):
        pole_map_plot("not a controller")
    with pytest.raises(TypeError):
        root_locus_plot(42)
    with pytest.raises(TypeError):
        response_plot(None)
