"""Diagnostics of closed-loop runs: runs that settle to a constant or sit on a bound.

Hankel DMD of such runs measures the noise, or the clipping, rather than the
closed-loop dynamics, so their eigenvalue errors say little about a design.
"""

import typing

import numpy as np

from ._validation import as_float_array

__all__ = ["DegenerateRuns", "degenerate_runs"]


class DegenerateRuns(typing.NamedTuple):
    """Per-run flags of :func:`degenerate_runs`, boolean arrays of shape ``(N,)``."""

    constant: np.ndarray
    saturated: np.ndarray

    @property
    def any(self):
        """Runs that are constant or saturated."""
        return self.constant | self.saturated


def degenerate_runs(plant, Y, U=None, X=None, *, tail=0.5, noise_factor=3.0,
                    saturated_fraction=0.5, rtol=1e-9):
    """Flag runs that are constant, or saturated, over their last part.

    Parameters
    ----------
    plant : systems.ControlSystem
        Gives the noise level and the state and input bounds.
    Y : array_like, shape (N, T, D)
        Measured runs.
    U : array_like, shape (N, T-1, J), optional
        Controls, before or after clipping. Without it, input saturation is
        not tested.
    X : array_like, shape (N, T, n), optional
        True states. Without it, state saturation is not tested.
    tail : float, default 0.5
        Fraction of the run that is examined, counted from its end (the
        last half by default).
    noise_factor : float, default 3.0
        A run is **constant** when, over the tail, the standard deviation of
        every measurement channel is at most ``noise_factor * noise_std``:
        it varies no more than its measurement noise would.
    saturated_fraction : float, default 0.5
        A run is **saturated** when on more than this fraction of the tail's
        steps some state is at a state bound or some control at (or beyond)
        an input bound.
    rtol : float, default 1e-9
        A value within ``rtol * max(1, |bound|)`` of a bound is at it.

    Returns
    -------
    DegenerateRuns
        Named tuple ``(constant, saturated)`` of boolean arrays ``(N,)``.

    Raises
    ------
    ValueError
        If the arrays have the wrong shapes or the thresholds are out of range.

    Examples
    --------
    >>> import numpy as np, systems
    >>> plant = systems.vanderpol()
    >>> Y = 0.01 * np.random.default_rng(0).standard_normal((2, 200, 2))
    >>> Y[1] += np.sin(0.3 * np.arange(200))[:, None]
    >>> degenerate_runs(plant, Y).constant
    array([ True, False])
    """
    Y = as_float_array(Y, "Y", ndim=3)
    N, T, D = Y.shape
    if D != plant.n_outputs:
        raise ValueError(f"Y must have {plant.n_outputs} channels (the plant's outputs), got shape {Y.shape}")
    if T < 2:
        raise ValueError(f"Y needs at least 2 samples per run, got shape {Y.shape}")
    if not 0 < tail <= 1:
        raise ValueError(f"tail must be in (0, 1], got {tail!r}")
    if not (np.isfinite(noise_factor) and noise_factor >= 0):
        raise ValueError(f"noise_factor must be finite and >= 0, got {noise_factor!r}")
    if not 0 <= saturated_fraction < 1:
        raise ValueError(f"saturated_fraction must be in [0, 1), got {saturated_fraction!r}")
    start = T - max(2, round(tail * T))
    std = Y[:, start:].std(axis=1)
    constant = (std <= noise_factor * plant.noise_std).all(axis=1)

    at_bound = np.zeros((N, T - start), dtype=bool)
    if X is not None:
        X = as_float_array(X, "X", ndim=3)
        if X.shape != (N, T, plant.n_states):
            raise ValueError(f"X must have shape ({N}, {T}, {plant.n_states}), got {X.shape}")
        at_bound |= _at_bound(X[:, start:], *plant.state_bounds, rtol)
    if U is not None:
        U = as_float_array(U, "U", ndim=3)
        if U.shape != (N, T - 1, plant.n_inputs):
            raise ValueError(f"U must have shape ({N}, {T - 1}, {plant.n_inputs}), got {U.shape}")
        # U[t] acts on the step t -> t+1; the tail's last sample has no control.
        at_bound[:, :-1] |= _at_bound(U[:, start:], *plant.input_bounds, rtol)
    saturated = at_bound.mean(axis=1) > saturated_fraction
    if X is None and U is None:
        saturated[:] = False
    return DegenerateRuns(constant, saturated)


def _at_bound(V, lo, hi, rtol):
    """Steps ``(N, T')`` at which some channel of ``V (N, T', m)`` is at or beyond a bound."""
    # An infinite bound is never reached.
    lo_t = lo + rtol * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
    hi_t = hi - rtol * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
    return ((V <= lo_t) | (V >= hi_t)).any(axis=-1)
