"""Pole maps, root loci and closed-loop responses of designed controllers.

Following python-control, each ``*_map`` function returns data and each
``*_plot`` function draws it and returns a :class:`control.ControlPlot`
with the figure, axes and lines. The MATLAB names are aliases at the end of
the module: ``pzmap`` (which, unlike python-control's ``pzmap``, takes a
controller) and ``rlocus``.

The eigenvalues of a pole-placement design live in three places, and the
pole map shows them together on the z-plane:

- the targets (``ctrl.poles``);
- the linear model the design was made on: open loop ``eig(A)`` and
  designed closed loop ``eig(A - B F)`` (the targets, up to rounding; SL
  on a 3-D measurement adds its extra pole);
- the eigenvalues that Hankel DMD measures on deterministic closed-loop
  runs of the real nonlinear plant, which are what the paper's error is
  computed from.
"""

import dataclasses
import itertools
import numbers

import numpy as np

from ._validation import as_float_array, as_positive_int, check_poles
from .dmd import eigenvalue_error

# An inset is drawn only when it magnifies at least 1 / _ZOOM_MAX times.
_ZOOM_MAX = 0.4

__all__ = ["PoleMapData", "RootLocusData", "pole_map", "pole_map_plot", "root_locus_map",
           "root_locus_plot", "response_plot", "pzmap", "root_locus", "rlocus"]

_MARKERS = {
    "measured": dict(marker=".", linestyle="", color="tab:orange", alpha=0.45, markersize=5,
                     label="measured, each run\n(Hankel DMD)"),
    "open_loop": dict(marker="x", linestyle="", color="tab:gray", markersize=8,
                      markeredgewidth=1.5, label="open loop eig(A)"),
    "designed": dict(marker="+", linestyle="", color="tab:blue", markersize=13,
                     markeredgewidth=1.8, label="designed eig(A - BF)"),
    "targets": dict(marker="o", linestyle="", markerfacecolor="none", color="black",
                    markersize=11, markeredgewidth=1.5, label="target"),
    "measured_mean": dict(marker="D", linestyle="", color="tab:red", markersize=7,
                          markeredgecolor="black", markeredgewidth=0.8,
                          label="measured mean"),
}


# ------------------------------------------------------------------ data

@dataclasses.dataclass
class PoleMapData:
    """The pole sets of a designed controller (:func:`pole_map`).

    Attributes
    ----------
    targets : numpy.ndarray of complex, shape (K,)
        The target set ``ctrl.poles``.
    open_loop : numpy.ndarray of complex, shape (n,), or None
        ``eig(A)`` of the design model (latent, ``n = K``, for koopman and
        sn; measurement space, ``n = D``, for sl). None for rl.
    designed : numpy.ndarray of complex, shape (n,), or None
        ``eig(A - B F)``: the targets, plus SL's extra poles when ``D > K``.
        None for rl.
    measured : numpy.ndarray of complex, shape (n_runs, K)
        Hankel DMD eigenvalues of each deterministic closed-loop run of the
        nonlinear plant, each row ordered to match `targets` (see
        :func:`pole_map`).
    measured_mean : numpy.ndarray of complex, shape (K,)
        Mean of `measured` over the runs, per target.
    errors : numpy.ndarray, shape (n_runs,)
        Each run's eigenvalue error (:func:`koopman_place.eigenvalue_error`).
    method, system : str
    dt : float
    """

    targets: np.ndarray
    open_loop: object
    designed: object
    measured: np.ndarray
    measured_mean: np.ndarray
    errors: np.ndarray
    method: str
    system: str
    dt: float

    @property
    def mae(self):
        """Mean eigenvalue error over the runs (what ``ctrl.evaluate`` returns for them)."""
        return float(np.mean(self.errors))

    @property
    def n_runs(self):
        return self.measured.shape[0]

    def plot(self, *args, **kwargs):
        """Draw with :func:`pole_map_plot`."""
        return pole_map_plot(self, *args, **kwargs)


@dataclasses.dataclass
class RootLocusData:
    """The root locus of a design's latent loop under a gain scaling (:func:`root_locus_map`).

    Attributes
    ----------
    gains : numpy.ndarray, shape (G,)
        Gain scalings ``k``, sorted; ``gains[design_index] == 1`` exactly.
    loci : numpy.ndarray of complex, shape (G, n)
        Closed-loop poles ``eig(A - k B F)`` at each gain, sorted into
        continuous branches by python-control.
    design_index : int
        Index of ``k = 1``, the designed gain.
    open_loop : numpy.ndarray of complex, shape (n,)
        ``eig(A)``, the start of the locus (``k = 0``).
    zeros : numpy.ndarray of complex
        Zeros of the loop ``L(z) = F (zI - A)^-1 B``, where branches end.
    designed : numpy.ndarray of complex, shape (n,)
        ``eig(A - B F)``.
    targets : numpy.ndarray of complex, shape (K,)
    loop : control.StateSpace
        ``ss(A, B, F, 0, dt)``, the loop transfer function.
    rldata : control.PoleZeroData
        python-control's root-locus data, for ``control.root_locus_plot``.
    method, system : str
    dt : float
    """

    gains: np.ndarray
    loci: np.ndarray
    design_index: int
    open_loop: np.ndarray
    zeros: np.ndarray
    designed: np.ndarray
    targets: np.ndarray
    loop: object
    rldata: object
    method: str
    system: str
    dt: float

    @property
    def at_design(self):
        """The locus at ``k = 1``: the designed closed-loop poles, ``(n,)``."""
        return self.loci[self.design_index]

    def plot(self, *args, **kwargs):
        """Draw with :func:`root_locus_plot`."""
        return root_locus_plot(self, *args, **kwargs)


def pole_map(ctrl, n_runs=50, seed=123, T=None):
    """Target, model and measured poles of a designed controller.

    Parameters
    ----------
    ctrl : koopman_place.PolePlacementController
        Any method; for ``"rl"`` (model-free) the model sets are None.
    n_runs : int, default 50
        Deterministic closed-loop runs measured by Hankel DMD.
    seed : int, default 123
        Initial states and measurement noise; the default gives the runs of
        ``ctrl.evaluate()``, so ``data.mae == ctrl.evaluate(n_runs)``.
    T : int, optional
        Samples per run (the design's, 200 by default).

    Returns
    -------
    PoleMapData

    Raises
    ------
    TypeError
        If `ctrl` is not a controller, or `n_runs`/`seed` not an int.
    ValueError
        If `n_runs` is not positive.

    Notes
    -----
    Hankel DMD returns each run's eigenvalues in its own order, so before
    averaging each row is matched to the targets by the permutation of
    least total distance (ties go to the identity, which keeps a conjugate
    pair's ``Im > 0`` member first, as in the targets). The two means of a
    conjugate target pair are then averaged into one exactly conjugate
    pair: a run whose estimates are two reals near a complex target pair
    thus contributes their midpoint, rather than an arbitrary assignment.

    Examples
    --------
    >>> import systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.plots import pole_map
    >>> from koopman_place.specs import poles_from_spec
    >>> plant = systems.vanderpol()
    >>> ctrl = design_pole_placement(plant, poles_from_spec(magnitude=0.96, angle=0.2),
    ...                              method="sl")
    >>> data = pole_map(ctrl, n_runs=10)
    >>> data.measured.shape, data.designed.shape
    ((10, 2), (2,))
    """
    ctrl = _check_controller(ctrl, "ctrl")
    n_runs = as_positive_int(n_runs, "n_runs")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    targets = check_poles(ctrl.poles, name="ctrl.poles")
    measured = _match_to_targets(np.asarray(ctrl.eigvals(n_runs=n_runs, seed=seed, T=T)), targets)
    errors = np.asarray(eigenvalue_error(targets, measured), dtype=float)
    mean = _symmetrise_pairs(measured.mean(axis=0), targets)
    open_loop = designed = None
    if _has_model(ctrl):
        A, B, F = ctrl.A, ctrl.B, ctrl.F
        open_loop = _sorted_eig(A)
        designed = _sorted_eig(A - B @ F)
    return PoleMapData(targets=targets, open_loop=open_loop, designed=designed,
                       measured=measured, measured_mean=mean, errors=errors,
                       method=ctrl.method, system=ctrl.plant.name, dt=ctrl.plant.dt)


def root_locus_map(ctrl, gains=None):
    """Root locus of the latent loop ``L(z) = F (zI - A)^-1 B`` under a gain scaling ``k``.

    The closed-loop poles of the design model under ``u = -k F g`` are
    ``eig(A - k B F)``: at ``k = 0`` the open loop ``eig(A)``, at ``k = 1``
    the designed poles (the targets). The locus shows how sensitive the
    placement is to the gain, the classical view of robustness to a gain
    error. Computed by :func:`control.root_locus_map` on
    ``control.ss(A, B, F, 0, dt)`` for one input; with ``J > 1`` inputs
    (which python-control's root locus refuses) the same scalar gain
    scales the whole ``J x J`` loop, the loci are ``eig(A - k B F)``
    sorted into branches as python-control sorts them, and the zeros are
    the loop's invariant zeros.

    Parameters
    ----------
    ctrl : koopman_place.PolePlacementController
        A model-based design (``"koopman"``, ``"sn"`` or ``"sl"``).
    gains : array_like of float, optional
        Gain scalings. ``k = 1`` is always added. Default: the gains
        python-control chooses for the main features of the locus (for
        ``J > 1``: 60 gains spaced geometrically on [2, 1e3]), plus 201
        evenly spaced gains on [0, 2] to resolve the neighbourhood of the
        design.

    Returns
    -------
    RootLocusData
        ``data.at_design`` is the locus at ``k = 1``.

    Raises
    ------
    TypeError
        If `ctrl` is not a controller, or `gains` is not real numeric data.
    ValueError
        If `ctrl` is model-free (``"rl"``), or `gains` is not 1-D and finite.

    Examples
    --------
    >>> import numpy as np, systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.plots import root_locus_map
    >>> lam = 0.96 * np.exp(0.2j)
    >>> ctrl = design_pole_placement(systems.vanderpol(), [lam, np.conj(lam)], method="sl")
    >>> data = root_locus_map(ctrl, gains=[0.0, 0.5, 2.0])
    >>> data.gains
    array([0. , 0.5, 1. , 2. ])
    >>> np.allclose(np.sort_complex(data.at_design), np.sort_complex(ctrl.poles))
    True
    """
    import control

    ctrl = _check_controller(ctrl, "ctrl")
    if not _has_model(ctrl):
        raise ValueError(f"ctrl: the {ctrl.method!r} controller is a model-free policy, with no "
                         f"latent loop F (zI - A)^-1 B to draw a root locus of; use a 'koopman', "
                         f"'sn' or 'sl' design")
    A, B, F = ctrl.A, ctrl.B, ctrl.F
    loop = control.ss(A, B, F, np.zeros((F.shape[0], B.shape[1])), ctrl.plant.dt,
                      name=f"{ctrl.plant.name}/{ctrl.method}")
    siso = B.shape[1] == 1
    if gains is None:
        if siso:
            auto = np.asarray(control.root_locus_map(loop).gains, dtype=float)
        else:
            auto = np.geomspace(2.0, 1e3, 60)
        k = np.concatenate([auto[np.isfinite(auto)], np.linspace(0.0, 2.0, 201)])
    else:
        k = as_float_array(gains, "gains")
        if k.ndim != 1 or k.size == 0:
            raise ValueError(f"gains must be a non-empty 1-D array, got shape {k.shape}")
    k = np.union1d(k, [1.0])
    if siso:
        rldata = control.root_locus_map(loop, gains=k)
    else:
        raw = np.linalg.eigvals(A[None] - k[:, None, None] * (B @ F)[None])
        rldata = control.PoleZeroData(np.linalg.eigvals(A), loop.zeros(), k, raw,
                                      dt=ctrl.plant.dt, sysname=loop.name, sys=loop)
    loci = np.asarray(rldata.loci, dtype=complex)
    return RootLocusData(gains=k, loci=loci, design_index=int(np.flatnonzero(k == 1.0)[0]),
                         open_loop=_sorted_eig(A), zeros=np.asarray(loop.zeros(), dtype=complex),
                         designed=_sorted_eig(A - B @ F), targets=check_poles(ctrl.poles),
                         loop=loop, rldata=rldata, method=ctrl.method, system=ctrl.plant.name,
                         dt=ctrl.plant.dt)


# --------------------------------------------------------------- drawing

def pole_map_plot(data, ax=None, grid=False, *, n_runs=50, seed=123, zoom=True, cloud=True,
                  legend=True, title=None):
    """Draw a pole map on the z-plane: targets, model poles and measured eigenvalues.

    Parameters
    ----------
    data : PoleMapData or koopman_place.PolePlacementController
        Pole-map data, or a controller to compute it for
        (``pole_map(ctrl, n_runs, seed)``).
    ax : matplotlib.axes.Axes, optional
        Axes to draw on; a new figure by default.
    grid : bool, default False
        Draw python-control's z-plane grid of constant damping ratio and
        natural frequency (:func:`control.grid.zgrid`; frequencies in
        units of ``pi / dt``).
    n_runs, seed : int
        Passed to :func:`pole_map` when `data` is a controller.
    zoom : bool, default True
        Add an inset zoomed on the upper half of the targets and of the
        measured eigenvalues, unless it would magnify less than 2.5 times.
    cloud : bool, default True
        Draw every run's measured eigenvalues, not only their mean.
    legend : bool, default True
    title : str, optional

    Returns
    -------
    cplt : control.ControlPlot
        ``cplt.figure``, ``cplt.axes`` (``(1, 1)``), ``cplt.legend`` and
        ``cplt.lines``, a dict mapping ``"unit_circle"``, ``"measured"``,
        ``"open_loop"``, ``"designed"``, ``"targets"``, ``"measured_mean"``
        to lists of :class:`matplotlib.lines.Line2D` of the main axes (the
        model sets are absent for a model-free controller). ``cplt.inset``
        is the zoomed axes, or None.

    Examples
    --------
    >>> import matplotlib; matplotlib.use("Agg")
    >>> import systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.plots import pzmap
    >>> from koopman_place.specs import poles_from_spec
    >>> ctrl = design_pole_placement(systems.vanderpol(),
    ...                              poles_from_spec(magnitude=0.96, angle=0.2), method="sl")
    >>> cplt = pzmap(ctrl, n_runs=10)
    >>> sorted(cplt.lines)
    ['designed', 'measured', 'measured_mean', 'open_loop', 'targets', 'unit_circle']
    """
    import control

    if not isinstance(data, PoleMapData):
        data = pole_map(_check_controller(data, "data"), n_runs=n_runs, seed=seed)
    own_figure = ax is None
    fig, ax = _figure_axes(ax, figsize=(7.4, 5.4))
    if grid:
        _zgrid(ax)
    lines = {"unit_circle": _unit_circle(ax)}
    lines.update(_draw_pole_sets(ax, data, cloud))
    main_box = _square_box([np.exp(1j * np.linspace(0, 2 * np.pi, 5)), data.targets,
                            data.measured_mean] + _present(data.open_loop, data.designed),
                           margin=0.12, cap=3.0)
    _set_box(ax, main_box)
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    inset = None
    if zoom:
        # The sets are conjugate-symmetric, so zoom on the upper half-plane;
        # not on the designed set: it equals the targets, apart from SL's
        # extra poles, which would widen the zoom.
        core = [_upper(data.targets), _upper(data.measured_mean)]
        cloud_up = _upper(data.measured.reshape(-1))
        if cloud_up.size:
            lo = np.quantile(cloud_up.real, 0.1), np.quantile(cloud_up.imag, 0.1)
            hi = np.quantile(cloud_up.real, 0.9), np.quantile(cloud_up.imag, 0.9)
            core.append(np.array([complex(*lo), complex(*hi)]))
        inset = _zoom_inset(ax, main_box, _square_box(core, margin=0.3, minimum=0.02),
                            "zoom, Im z >= 0")
    if inset is not None:
        _draw_pole_sets(inset, data, cloud)
        _unit_circle(inset)
        ax.indicate_inset_zoom(inset, edgecolor="0.4")
    leg = _legend(ax, own_figure, handles=[v[0] for k, v in lines.items()
                                                if k != "unit_circle" and v],
                  title=f"{data.n_runs} runs, MAE {data.mae:.3g}") if legend else None
    if title is None:
        title = f"Pole map: {data.system}, {data.method} design"
    ax.set_title(title)
    cplt = control.ControlPlot(lines, np.array([[ax]]), fig, legend=leg)
    cplt.inset = inset
    return cplt


def root_locus_plot(data, gains=None, ax=None, grid=False, *, zoom=True, legend=True,
                    title=None):
    """Draw the root locus of a design's latent loop, marking k = 1 and the targets.

    Parameters
    ----------
    data : RootLocusData or koopman_place.PolePlacementController
        Root-locus data, or a model-based controller to compute it for
        (``root_locus_map(ctrl, gains)``).
    gains : array_like of float, optional
        Passed to :func:`root_locus_map` when `data` is a controller.
    ax : matplotlib.axes.Axes, optional
    grid : bool, default False
        Draw python-control's z-plane damping / frequency grid.
    zoom : bool, default True
        Add an inset on the locus for ``0 <= k <= 2`` around the design,
        unless it would magnify less than 2.5 times.
    legend : bool, default True
    title : str, optional

    Returns
    -------
    cplt : control.ControlPlot
        ``cplt.lines`` is a dict mapping ``"unit_circle"``, ``"open_loop"``
        (the locus start, ``eig(A)``), ``"zeros"``, ``"loci"``,
        ``"designed"`` (``k = 1``) and ``"targets"`` to lists of Line2D of
        the main axes; ``cplt.inset`` is the zoomed axes, or None.

    Examples
    --------
    >>> import matplotlib; matplotlib.use("Agg")
    >>> import numpy as np, systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.plots import rlocus
    >>> lam = 0.96 * np.exp(0.2j)
    >>> ctrl = design_pole_placement(systems.vanderpol(), [lam, np.conj(lam)], method="sl")
    >>> cplt = rlocus(ctrl)
    >>> len(cplt.lines["loci"])
    2
    """
    import control

    if not isinstance(data, RootLocusData):
        data = root_locus_map(_check_controller(data, "data"), gains=gains)
    own_figure = ax is None
    fig, ax = _figure_axes(ax, figsize=(7.4, 5.4))
    if grid:
        _zgrid(ax)
    lines = {"unit_circle": _unit_circle(ax)}
    # python-control draws the open-loop poles, the zeros and the branches;
    # on our axes it draws no grid and sets no title, which we add ourselves.
    cplt = control.pole_zero_plot(data.rldata, ax=ax, color="tab:blue", show_legend=False)
    lines["open_loop"] = list(cplt.lines[0, 0])
    lines["zeros"] = list(cplt.lines[0, 1])
    lines["loci"] = list(cplt.lines[0, 2])
    for ln in lines["open_loop"]:
        ln.set_label("open loop eig(A) (k = 0)")
    for ln in lines["zeros"]:
        ln.set_label("zeros of F (zI - A)^-1 B")
    for i, ln in enumerate(lines["loci"]):
        ln.set_label("locus eig(A - k BF)" if i == 0 else "_locus")
    z = data.at_design
    lines["designed"] = ax.plot(z.real, z.imag, marker="s", linestyle="", color="tab:blue",
                                markeredgecolor="black", markersize=7, zorder=5,
                                label="designed gain k = 1")
    t = data.targets
    lines["targets"] = ax.plot(t.real, t.imag, **{**_MARKERS["targets"], "zorder": 6})
    # Frame the unit circle and the locus within |z| <= 2.5; branches that
    # run to infinity leave the frame.
    main_box = _square_box([np.exp(1j * np.linspace(0, 2 * np.pi, 5)), data.open_loop, t, z,
                            data.zeros, data.loci], margin=0.05, cap=2.5)
    _set_box(ax, main_box)
    inset = None
    if zoom:
        near = data.loci[(data.gains >= 0) & (data.gains <= 2.0)]
        inset = _zoom_inset(ax, main_box, _square_box([t, z, data.open_loop, near], margin=0.1,
                                                      minimum=0.02), "zoom, 0 <= k <= 2")
    if inset is not None:
        _unit_circle(inset)
        inset.plot(data.loci.real, data.loci.imag, color="tab:blue", lw=1.2)
        for key in ("open_loop", "zeros"):
            ln = lines[key][0] if lines[key] else None
            if ln is not None:
                inset.plot(*ln.get_data(), linestyle="", marker=ln.get_marker(),
                           color="tab:blue", markerfacecolor=ln.get_markerfacecolor(),
                           markersize=ln.get_markersize(), markeredgewidth=1.5)
        inset.plot(z.real, z.imag, marker="s", linestyle="", color="tab:blue",
                   markeredgecolor="black", markersize=7, zorder=5)
        inset.plot(t.real, t.imag, **{**_MARKERS["targets"], "zorder": 6})
        ax.indicate_inset_zoom(inset, edgecolor="0.4")
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    leg = None
    if legend:
        handles = [h for key in ("open_loop", "zeros", "loci", "designed", "targets")
                   for h in lines[key][:1]]
        leg = _legend(ax, own_figure, handles=handles,
                      title=f"k in [{data.gains[0]:.3g}, {data.gains[-1]:.3g}]")
    if title is None:
        title = f"Root locus: {data.system}, {data.method} design, u = -k F g"
    ax.set_title(title)
    cplt = control.ControlPlot(lines, np.array([[ax]]), fig, legend=leg)
    cplt.inset = inset
    return cplt


def response_plot(ctrl, n_runs=3, T=None, seed=0, *, x0=None, integrator="fast", noise=True,
                  title=None):
    """Measurements and control against time for a few deterministic closed-loop runs.

    The controlled counterpart of the paper's Figure 3 (which shows
    measurement sequences under random control): one axes per measurement
    ``y_d`` and per input ``u_j``, with the input bounds dashed.

    Parameters
    ----------
    ctrl : koopman_place.PolePlacementController
    n_runs : int, default 3
        Runs from the plant's initial-state box (ignored when `x0` is given).
    T : int, optional
        Samples per run (the design's, 200 by default).
    seed : int, default 0
    x0 : array_like of shape (N, n), optional
        Initial states.
    integrator : {"fast", "cvodes"}
    noise : bool, default True
        Add the plant's measurement noise to the plotted measurements.
    title : str, optional

    Returns
    -------
    cplt : control.ControlPlot
        ``cplt.axes`` has shape ``(D + J, 1)``, measurements first;
        ``cplt.lines[i, 0]`` lists the lines of axes ``i``, one per run.
        ``cplt.data`` holds ``(t, Y, U)`` with ``t`` in seconds.

    Examples
    --------
    >>> import matplotlib; matplotlib.use("Agg")
    >>> import numpy as np, systems
    >>> from koopman_place import design_pole_placement
    >>> from koopman_place.plots import response_plot
    >>> lam = 0.96 * np.exp(0.2j)
    >>> ctrl = design_pole_placement(systems.vanderpol(), [lam, np.conj(lam)], method="sl")
    >>> response_plot(ctrl, n_runs=2).axes.shape
    (3, 1)
    """
    import control
    import matplotlib.pyplot as plt

    ctrl = _check_controller(ctrl, "ctrl")
    plant = ctrl.plant
    if x0 is None:
        Y, U, _ = ctrl.simulate(as_positive_int(n_runs, "n_runs"), T=T, seed=seed,
                                integrator=integrator, noise=noise)
    else:
        Y, U, _ = ctrl.simulate(x0, T=T, seed=seed, integrator=integrator, noise=noise)
    N, n_t, D = Y.shape
    J = U.shape[-1]
    t = np.arange(n_t) * plant.dt
    fig, axes = plt.subplots(D + J, 1, sharex=True, figsize=(8.0, 1.9 * (D + J) + 0.8),
                             squeeze=False)
    lines = np.empty((D + J, 1), dtype=object)
    colors = [f"C{i % 10}" for i in range(N)]
    for d in range(D):
        ax = axes[d, 0]
        lines[d, 0] = [ax.plot(t, Y[i, :, d], color=colors[i], lw=1.2, label=f"run {i + 1}")[0]
                       for i in range(N)]
        ax.set_ylabel(f"$y_{{{d + 1}}}$")
        ax.grid(alpha=0.3)
    lo, hi = plant.input_bounds
    for j in range(J):
        ax = axes[D + j, 0]
        # A zero-order hold: u[t] acts on [t dt, (t+1) dt).
        lines[D + j, 0] = [ax.step(t[:-1], U[i, :, j], where="post", color=colors[i],
                                   lw=1.0)[0] for i in range(N)]
        for b in (lo[j], hi[j]):
            if np.isfinite(b):
                ax.axhline(b, color="0.35", ls="--", lw=0.8)
        ax.set_ylabel(f"$u_{{{j + 1}}}$" if J > 1 else "$u$")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 0].set_xlim(t[0], t[-1])
    leg = None
    if N > 1:
        # Above the first axes, clear of the curves.
        leg = axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8,
                                ncol=min(N, 6), frameon=False, borderaxespad=0.2)
    if title is None:
        lam = ", ".join(f"{p.real:.3g}{p.imag:+.3g}j" for p in ctrl.poles)
        title = f"Closed loop: {plant.name}, {ctrl.method} design, target poles {{{lam}}}"
        if len(ctrl.poles) > 2:
            # Four or more poles do not fit on one line of the figure's width.
            title = title.replace(", target poles", ",\ntarget poles")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    cplt = control.ControlPlot(lines, axes, fig, legend=leg)
    cplt.data = (t, Y, U)
    return cplt


# ---------------------------------------------------------------- helpers

def _check_controller(ctrl, name):
    from .controller import PolePlacementController
    if not isinstance(ctrl, PolePlacementController):
        raise TypeError(f"{name} must be a PolePlacementController (from "
                        f"design_pole_placement), got {type(ctrl).__name__}")
    return ctrl


def _has_model(ctrl):
    # A model-free (rl) controller's A raises AttributeError.
    try:
        ctrl.A
    except AttributeError:
        return False
    return True


def _sorted_eig(M):
    lam = np.linalg.eigvals(M)
    return lam[np.lexsort((-lam.imag, -lam.real))]


def _match_to_targets(measured, targets):
    """Reorder each row of `measured` (N, K) to the permutation nearest `targets` (K,)."""
    N, K = measured.shape
    # Stable pre-order: Im > 0 first, then by real part, so that exact ties
    # (equidistant estimates) resolve the same way as the targets' order.
    pre = np.lexsort((-measured.real, -measured.imag), axis=-1)
    measured = np.take_along_axis(measured, pre, axis=-1)
    if K <= 7:
        perms = np.array(list(itertools.permutations(range(K))))     # identity first
        cost = np.abs(measured[:, perms] - targets).sum(axis=-1)     # (N, K!)
        best = perms[np.argmin(cost, axis=1)]
        return np.take_along_axis(measured, best, axis=-1)
    from scipy.optimize import linear_sum_assignment
    out = np.empty_like(measured)
    for i in range(N):
        r, c = linear_sum_assignment(np.abs(targets[:, None] - measured[i][None, :]))
        out[i, r] = measured[i, c]
    return out


def _symmetrise_pairs(mean, targets):
    # targets are canonical (check_poles): pairs come first as (p, conj p).
    mean = mean.copy()
    i = 0
    while i < len(targets) - 1 and targets[i].imag > 0:
        m = 0.5 * (mean[i] + np.conj(mean[i + 1]))
        mean[i], mean[i + 1] = m, np.conj(m)
        i += 2
    return mean


def _present(*sets):
    return [s for s in sets if s is not None and len(s)]


def _figure_axes(ax, figsize):
    import matplotlib.pyplot as plt
    if ax is None:
        # A fixed layout: a square z-plane on the left, the legend on the
        # right. (Constrained layout with an equal-aspect axes and an outside
        # legend pushes the y label off the figure.)
        fig, ax = plt.subplots(figsize=figsize)
        fig.subplots_adjust(left=0.1, right=0.7, bottom=0.1, top=0.92)
        return fig, ax
    return ax.figure, ax


def _upper(z):
    z = np.asarray(z, dtype=complex).reshape(-1)
    return z[z.imag >= 0]


def _legend(ax, own_figure, handles, title):
    kw = dict(handles=handles, fontsize=9, title=title, title_fontsize=9)
    if own_figure:
        return ax.legend(loc="center left", bbox_to_anchor=(1.04, 0.5), **kw)
    return ax.legend(loc="best", **kw)


def _unit_circle(ax):
    th = np.linspace(0.0, 2 * np.pi, 721)
    lines = ax.plot(np.cos(th), np.sin(th), color="0.3", lw=0.9, zorder=1, label="_unit circle")
    ax.axhline(0.0, color="0.6", lw=0.5, zorder=0)
    ax.axvline(0.0, color="0.6", lw=0.5, zorder=0)
    return lines


def _zgrid(ax):
    import matplotlib.pyplot as plt
    from control.grid import zgrid
    # zgrid draws on `ax` but fixes the aspect of the *current* axes.
    previous = plt.gca() if plt.get_fignums() else None
    plt.sca(ax)
    try:
        zgrid(ax=ax)
    finally:
        if previous is not None and previous is not ax:
            plt.sca(previous)


def _draw_pole_sets(ax, data, cloud):
    lines = {}
    if cloud and data.measured.size:
        m = data.measured.reshape(-1)
        lines["measured"] = ax.plot(m.real, m.imag, zorder=2, **_MARKERS["measured"])
    for key, values in (("open_loop", data.open_loop), ("designed", data.designed),
                        ("targets", data.targets), ("measured_mean", data.measured_mean)):
        if values is None:
            continue
        values = np.asarray(values)
        lines[key] = ax.plot(values.real, values.imag, zorder=4, **_MARKERS[key])
    return lines


def _square_box(sets, margin, minimum=0.0, cap=None):
    """Centre and half-width ``(cx, cy, half)`` of a square around the finite points of `sets`."""
    pts = np.concatenate([np.asarray(s, dtype=complex).reshape(-1) for s in sets])
    pts = pts[np.isfinite(pts)]
    if cap is not None:
        pts = pts[np.abs(pts) <= cap]
    if pts.size == 0:
        pts = np.array([-1.0, 1.0], dtype=complex)
    cx = 0.5 * (pts.real.min() + pts.real.max())
    cy = 0.5 * (pts.imag.min() + pts.imag.max())
    half = 0.5 * max(np.ptp(pts.real), np.ptp(pts.imag))
    return cx, cy, max(half * (1 + 2 * margin), minimum, 1e-3)


def _set_box(ax, box):
    cx, cy, half = box
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal", adjustable="box")


def _zoom_inset(ax, main_box, zoom_box, title):
    """An inset on `zoom_box`, or None when it would show little more than the main axes."""
    if zoom_box[2] > _ZOOM_MAX * main_box[2]:
        return None
    inset = ax.inset_axes([0.12, 0.07, 0.38, 0.38])
    _set_box(inset, zoom_box)
    inset.tick_params(labelsize=7)
    inset.set_title(title, fontsize=7, pad=2)
    return inset


# MATLAB-style names (python-control's own pzmap takes an LTI system; ours a controller).
pzmap = pole_map_plot
root_locus = root_locus_plot
rlocus = root_locus_plot
