"""Figures 2 and 3 of the paper from a results folder (matplotlib, Agg; PNG and PDF).

- Figure 2: measurement sequences under uniform random control, one panel
  per system (``plant.random_control_data``, the SL / SN identification
  data), each measurement element against time.
- Figure 3: controlled runs of the proposed method, one panel per system
  (rows) and target (columns). Each panel replays the stored controller of
  seed 0 (``OUT/controllers/<run id>.npz``, saved by the sweep) on one run
  from the first initial state of that seed's evaluation
  (``seed = 10,000 + 0``), and shows its MAE over the evaluation runs.
  Targets without a stored controller are left empty, with a note.

The figures use :class:`matplotlib.figure.Figure` with the Agg canvas
directly, so they neither need a display nor change pyplot's global state.
"""

import os

import numpy as np

from .profiles import TARGETS
from .store import read_records
from .tables import SYSTEM_LABELS

__all__ = ["figure2", "figure3", "make_figures"]

_SYSTEM_ORDER = ("vanderpol", "fitzhugh_nagumo", "duffing", "rossler")


def _new_figure(width, height):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, folder, name):
    os.makedirs(folder, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        path = os.path.join(folder, f"{name}.{ext}")
        fig.savefig(path, dpi=150)
        paths.append(path)
    return paths


def _plot_sequence(ax, Y, dt=None):
    t = np.arange(Y.shape[0])
    for d in range(Y.shape[1]):
        ax.plot(t, Y[:, d], lw=0.9, label=f"$y_{d + 1}$")
    ax.set_xlabel("time step $t$")
    ax.grid(alpha=0.3)


def figure2(folder, systems=None, seed=0, T=200):
    """Figure 2: one measurement sequence under random control per system.

    Parameters
    ----------
    folder : str
        Where ``figure2.png`` and ``figure2.pdf`` go.
    systems : sequence of str, optional
        Default: the four paper systems.
    seed : int, default 0
        Seed of ``random_control_data`` (the identification data of seed 0).
    T : int, default 200

    Returns
    -------
    list of str
        The written paths.
    """
    import systems as _systems
    names = list(systems or _SYSTEM_ORDER)
    fig = _new_figure(2.8 * len(names), 2.6)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        plant = _systems.get_system(name)
        Y, _ = plant.random_control_data(n_sequences=1, T=T, seed=seed)
        _plot_sequence(ax, Y[0])
        ax.set_title(SYSTEM_LABELS.get(name, name))
    axes[0].set_ylabel("measurement $y_t$")
    axes[-1].legend(fontsize="small", loc="upper right")
    fig.suptitle("Measurement sequences with random control")
    return _save(fig, folder, "figure2")


def _controller_records(records, method, seed):
    chosen = {}
    for rec in records:
        if rec.get("status") != "ok" or rec.get("method") != method or not rec.get("controller"):
            continue
        if seed is not None and rec.get("seed") != seed:
            continue
        t = rec["target"]
        key = (rec["system"], round(t["abs"], 4), round(t["arg"], 4))
        if key not in chosen or rec["seed"] < chosen[key]["seed"]:
            chosen[key] = rec
    return chosen


def figure3(results, folder=None, method="koopman", seed=0, targets=None):
    """Figure 3: controlled runs of `method` per system (rows) and target (columns).

    Parameters
    ----------
    results : str
        Results folder of the sweep (controllers are in ``results/controllers``).
    folder : str, optional
        Output folder (default ``results/figures``).
    method : str, default "koopman"
    seed : int or None, default 0
        Whose controllers; None takes the smallest seed stored.
    targets : sequence of (abs, arg), optional
        Columns (default: the paper's six targets, those present).

    Returns
    -------
    list of str
    """
    import systems as _systems

    from ..controller import load_controller
    folder = folder or os.path.join(results, "figures")
    plants = {}
    chosen = _controller_records(read_records(results), method, seed)
    systems = [s for s in _SYSTEM_ORDER if any(k[0] == s for k in chosen)]
    systems += sorted({k[0] for k in chosen} - set(systems))
    cols = [tuple(round(v, 4) for v in t) for t in (targets or TARGETS)]
    cols = [t for t in cols if any(k[1:] == t for k in chosen)] or cols
    if not systems:
        systems = list(_SYSTEM_ORDER)
    fig = _new_figure(2.3 * len(cols), 1.9 * len(systems) + 0.4)
    axes = fig.subplots(len(systems), len(cols), squeeze=False)
    for i, system in enumerate(systems):
        for j, (a, g) in enumerate(cols):
            ax = axes[i, j]
            rec = chosen.get((system, a, g))
            if i == 0:
                ax.set_title(f"$|\\lambda|={a:g}$, $\\arg\\lambda={g:g}$", fontsize="medium")
            if j == 0:
                ax.set_ylabel(SYSTEM_LABELS.get(system, system))
            if rec is None:
                ax.text(0.5, 0.5, "no stored\ncontroller", ha="center", va="center",
                        transform=ax.transAxes, color="0.5")
                ax.set_xticks([])
                ax.set_yticks([])
                continue
            # One plant per system, so its compiled simulator is built once.
            if system not in plants:
                plants[system] = _systems.get_system(system)
            ctrl = load_controller(os.path.join(results, rec["controller"]), plant=plants[system])
            Y, _, _ = ctrl.simulate(n_runs=1, seed=rec["config"]["evaluation"]["seed"])
            _plot_sequence(ax, Y[0])
            ax.text(0.98, 0.04, f"MAE {rec['mae']:.3f}", ha="right", va="bottom",
                    transform=ax.transAxes, fontsize="small")
            if i != len(systems) - 1:
                ax.set_xlabel("")
    label = {"koopman": "the proposed method"}.get(method, method)
    fig.suptitle(f"Controlled dynamics by {label} (seed {seed}) for each target eigenvalue")
    return _save(fig, folder, "figure3" if method == "koopman" else f"figure3_{method}")


def make_figures(results, folder=None, systems=None):
    """Figures 2 and 3 for a results folder; returns the written paths."""
    folder = folder or os.path.join(results, "figures")
    if systems is None:
        names = {r.get("system") for r in read_records(results)}
        systems = [s for s in _SYSTEM_ORDER if s in names] or None
    return figure2(folder, systems=systems) + figure3(results, folder)
