"""The model-based textbook design: linearise at an operating point, discretise by ZOH, place the poles.

Unlike SL, SN and the Koopman policy it needs no data, only the plant's
equations: ``u = u_e - K (x - x_e)`` with ``eig(A - B K)`` the target poles
(completed with extra real poles when the plant has more states than there
are targets, as in SL).
"""

import dataclasses
import time

import control
import numpy as np
import torch

from koopman_place._validation import as_float_array, check_poles, complete_pole_set
from koopman_place.acker import acker_np
from koopman_place.controller import PolePlacementController
from koopman_place.policies import MLPPolicy
from koopman_place.registry import MethodSpec, register_method

__all__ = ["LinearizationDesign", "linearization_design", "design_linearize", "METHOD"]

# Measurement Jacobians worse conditioned than this are not inverted.
_MAX_OUTPUT_COND = 1e10


@dataclasses.dataclass
class LinearizationDesign:
    """Result of :func:`linearization_design`.

    Attributes
    ----------
    x_e : numpy.ndarray, shape (n,)
    u_e : numpy.ndarray, shape (J,)
        The operating point.
    rule : str
        How it was chosen: ``"origin"``, ``"natural"`` (see
        :meth:`systems.ControlSystem.operating_point`) or ``"given"``.
    A, B : numpy.ndarray, shapes (n, n), (n, J)
        The zero-order-hold discretisation of the linearisation.
    poles : numpy.ndarray of complex, shape (K,)
        The target poles.
    design_poles : numpy.ndarray of complex, shape (n,)
        The placed set: targets plus extra poles.
    K : numpy.ndarray, shape (J, n)
        State-feedback gain, ``eig(A - B K) = design_poles``.
    W, b : numpy.ndarray, shapes (J, D), (J,)
        The control law on the measurements, ``u = W y + b``; for an identity
        output ``W = -K`` and ``b = u_e + K x_e``.
    gain_method : str
        ``"place"`` (control.place) or ``"acker"`` (repeated poles, one input).
    """

    x_e: np.ndarray
    u_e: np.ndarray
    rule: str
    A: np.ndarray
    B: np.ndarray
    poles: np.ndarray
    design_poles: np.ndarray
    K: np.ndarray
    W: np.ndarray
    b: np.ndarray
    gain_method: str

    def policy(self):
        """The law ``u = W y + b`` as a one-layer affine :class:`~koopman_place.policies.MLPPolicy`.

        Its single layer has ``W`` of shape ``(1, J, D)`` and ``b`` of shape
        ``(1, J)``, so it runs on the compiled closed-loop path.
        """
        return MLPPolicy([(torch.from_numpy(self.W.copy())[None],
                           torch.from_numpy(self.b.copy())[None])])


def linearization_design(plant, poles, operating_point=None, extra_poles=None, tol=1e-8):
    """Pole placement on the ZOH discretisation of the plant linearised at an operating point.

    Parameters
    ----------
    plant : systems.ControlSystem
    poles : array_like, shape (K,)
        Target discrete-time poles, closed under conjugation, ``K <= n``.
    operating_point : None, str or pair (x_e, u_e), optional
        ``None`` or a rule name (``"auto"``, ``"origin"``, ``"natural"``):
        :meth:`systems.ControlSystem.operating_point` chooses it. A pair gives
        it explicitly; it must be an equilibrium within the bounds.
    extra_poles : array_like, shape (n - K,), optional
        Poles placed besides the targets when ``n > K``; by default real
        poles at ``0.5 max |poles|``
        (:func:`koopman_place._validation.complete_pole_set`).
    tol : float, default 1e-8
        A given operating point must satisfy ``max |f(x_e, u_e)| <= tol``.

    Returns
    -------
    LinearizationDesign

    Raises
    ------
    ValueError
        If the operating point has the wrong shape, is not an equilibrium, or
        ``u_e`` is outside the input bound; if the poles cannot be placed
        (uncontrollable linearisation, a pole repeated more than ``rank B``
        times on a multi-input plant); if the output is not the identity and
        its Jacobian at ``x_e`` is not square and invertible.

    Notes
    -----
    The gain comes from :func:`control.place`, which cannot place a pole more
    often than ``rank B``; on a single-input plant repeated poles (``{1, 1}``,
    say) use Ackermann's formula (:func:`koopman_place.acker_np`) instead.
    For a measurement ``y = h(x)`` with square invertible ``C = dh/dx`` at
    ``x_e``, the state deviation is estimated as ``C^-1 (y - h(x_e))``, so
    ``W = -K C^-1`` and ``b = u_e + K C^-1 h(x_e)``.

    Examples
    --------
    >>> import systems
    >>> d = linearization_design(systems.duffing(), [0.9 + 0.1j, 0.9 - 0.1j])
    >>> d.rule, d.K.shape
    ('origin', (1, 2))
    """
    targets = check_poles(poles)
    n, J = plant.n_states, plant.n_inputs
    x_e, u_e, rule = _operating_point(plant, operating_point, tol)
    A, B = plant.linearize(x_e, u_e)
    design = complete_pole_set(targets, n, extra_poles, label="the linearisation design")

    rank_b = np.linalg.matrix_rank(B)
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    if np.linalg.matrix_rank(ctrb) < n:
        raise ValueError(f"the linearisation of {plant.name!r} at x_e = {x_e.tolist()}, "
                         f"u_e = {u_e.tolist()} is not controllable, so its poles cannot be placed")
    multiplicity = max(int(np.sum(np.abs(design - p) <= 1e-8 * max(1.0, abs(p)))) for p in design)
    if multiplicity > rank_b:
        if J != 1:
            raise ValueError(f"a pole is repeated {multiplicity} times, more than rank(B) = "
                             f"{rank_b}, which control.place cannot place on this "
                             f"{J}-input plant; separate the repeated poles slightly")
        K = acker_np(A, B, design)
        method = "acker"
    else:
        K = np.asarray(control.place(A, B, design), dtype=float).reshape(J, n)
        method = "place"

    W, b = _measurement_law(plant, K, x_e, u_e)
    return LinearizationDesign(x_e=x_e, u_e=u_e, rule=rule, A=A, B=B, poles=targets,
                               design_poles=design, K=K, W=W, b=b, gain_method=method)


def _operating_point(plant, operating_point, tol):
    if operating_point is None or isinstance(operating_point, str):
        op = plant.operating_point(rule=operating_point or "auto")
        return op.x, op.u, op.rule
    try:
        x_e, u_e = operating_point
    except (TypeError, ValueError):
        raise TypeError(f"operating_point must be None, a rule name or a pair (x_e, u_e), "
                        f"got {operating_point!r}") from None
    x_e = as_float_array(x_e, "operating_point x_e").ravel()
    u_e = as_float_array(u_e, "operating_point u_e").ravel()
    if x_e.shape != (plant.n_states,):
        raise ValueError(f"operating_point x_e must have shape ({plant.n_states},), got {x_e.shape}")
    if u_e.shape != (plant.n_inputs,):
        raise ValueError(f"operating_point u_e must have shape ({plant.n_inputs},), got {u_e.shape}")
    lo, hi = plant.input_bounds
    if not ((lo <= u_e) & (u_e <= hi)).all():
        raise ValueError(f"operating_point u_e = {u_e.tolist()} is outside the input bound "
                         f"[{lo.tolist()}, {hi.tolist()}]")
    lo, hi = plant.state_bounds
    if not ((lo <= x_e) & (x_e <= hi)).all():
        raise ValueError(f"operating_point x_e = {x_e.tolist()} is outside the state bound")
    res = np.abs(np.asarray(plant.rhs_function()(x_e, u_e), dtype=float)).max()
    if res > tol:
        raise ValueError(f"operating_point is not an equilibrium: max |f(x_e, u_e)| = {res:.3g} "
                         f"> tol = {tol:g}")
    return x_e, u_e, "given"


def _measurement_law(plant, K, x_e, u_e):
    """``u = W y + b`` from ``u = u_e - K (x - x_e)`` through the linearised output.

    With ``C = dh/dx`` at ``x_e`` the state is recovered as ``x - x_e = C^-1 (y - y_e)``, and by
    least squares, ``C^+ (y - y_e)``, when there are more measurements than states (``C`` of full
    column rank). Fewer measurements than states, or a ``C`` whose condition number exceeds
    ``1e10``, leave the state undefined: a ValueError.
    """
    if plant.output is plant.states:
        return -K, u_e + K @ x_e
    C = plant.output_jacobian(x_e)
    D, n = C.shape
    cond = np.linalg.cond(C) if D >= n else np.inf
    if D < n or cond > _MAX_OUTPUT_COND:
        why = (f"fewer measurements ({D}) than states ({n})" if D < n
               else f"condition {cond:.3g}")
        raise ValueError(f"the measurement of {plant.name!r} is not the identity and its Jacobian "
                         f"dh/dx at x_e has shape {C.shape}, {why}: the state cannot be recovered "
                         f"from y, so state feedback is undefined")
    KC = np.linalg.solve(C.T, K.T).T if D == n else K @ np.linalg.pinv(C)
    y_e = np.asarray(plant.output_function()(x_e), dtype=float).ravel()
    return -KC, u_e + KC @ y_e


def design_linearize(plant, jobs, options, *, cache=None):
    """Textbook controllers ``u = u_e - K (y - x_e)`` for each ``(poles, seed)`` job.

    Needs the plant's equations (it reads the CasADi model), unlike the
    data-driven methods; it is the reference a data-driven design has to
    reach. No training and no randomness: the seed is recorded only. The
    operating point follows decision D9 of the README unless
    ``options.operating_point`` gives ``(x_e, u_e)`` or a rule name.
    """
    t0 = time.perf_counter()
    out = []
    for target, seed in jobs:
        d = linearization_design(plant, target, operating_point=options.operating_point,
                                 extra_poles=options.extra_poles)
        out.append(PolePlacementController(
            plant, "linearize", target, d.policy(),
            model={"A": d.A, "B": d.B, "F": d.K, "design_poles": d.design_poles,
                   "x_e": d.x_e, "u_e": d.u_e},
            info={"seed": seed, "wall_time": (time.perf_counter() - t0) / len(jobs),
                  "operating_point_rule": d.rule, "x_e": d.x_e.tolist(), "u_e": d.u_e.tolist(),
                  "gain_method": d.gain_method},
            options=options))
    return out


METHOD = register_method(MethodSpec(
    "linearize", design_linearize, needs_model=True,
        summary="textbook design: linearise at the operating point (D9), ZOH, control.place; "
                "needs the equations"))
