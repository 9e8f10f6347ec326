"""Pole-placement design for nonlinear plants: ``design_pole_placement(system, poles)``.

Every method returns the same controller type
(:class:`~koopman_place.PolePlacementController`) and is found by name in
the method registry (:mod:`koopman_place.registry`):

- ``"koopman"`` (default): the paper's end-to-end learner,
  ``u = -acker(A, B, poles) psi(y)``, pretrained with SN, then trained by
  REINFORCE through the Ackermann layer (:mod:`koopman_place.koopman`).
- ``"sl"``: least-squares linear model ``y[t+1] = A y[t] + B u[t]``, then
  Ackermann, fixed: ``u = -F y`` (:mod:`baselines.sl`).
- ``"sn"``: Koopman autoencoder identification, then Ackermann, fixed:
  ``u = -F psi(y)`` (:mod:`baselines.sn`).
- ``"rl"``: model-free REINFORCE with a plain MLP policy (:mod:`baselines.rl`).
"""

import numpy as np

from ._validation import as_seed, check_hankel_rank, check_poles, warn_unstable
from .acker import ControllabilityError
from .options import DesignOptions
from .registry import available_methods, get_method

__all__ = ["design_pole_placement", "design_many"]


def _check_plant(system):
    from systems import ControlSystem
    if not isinstance(system, ControlSystem):
        raise TypeError(f"system must be a systems.ControlSystem, got {type(system).__name__}")
    if system.input_has_no_effect():
        raise ControllabilityError(
            f"system {system.name!r}: the input has no effect on the dynamics (df/du = 0 "
            f"identically), so no controller can move its poles")
    return system


def _check_method(method, system):
    if not isinstance(method, str):
        raise ValueError(f"method must be one of {available_methods()}, got {method!r}")
    spec = get_method(method)
    if spec.single_input and system.n_inputs != 1:
        raise ValueError(f"method {method!r} designs for single-input plants only, but system "
                         f"{system.name!r} has {system.n_inputs} inputs")
    if not system.has_input_bounds:
        raise ValueError(f"system {system.name!r} has no finite input bounds; every method needs "
                         f"them (random-control identification data, exploration noise sigma^2 = "
                         f"half the bound width, clipping)")
    lo, hi = system.input_bounds
    if np.any(hi <= lo):
        bad = np.flatnonzero(hi <= lo).tolist()
        raise ValueError(f"system {system.name!r} has input_bounds of zero width at input(s) "
                         f"{bad}: a design needs room to move the input (random-control data, "
                         f"exploration noise sigma^2 = half the bound width)")
    return spec


def _check_seed(seed):
    return as_seed(seed)


def design_many(system, jobs, method="koopman", *, sn_fits=None, **options):
    """Design one controller per ``(poles, seed)`` job, trained side by side as one batch.

    This is what :func:`design_pole_placement` calls with a single job; the
    experiment sweep calls it with all targets and seeds of a system, so
    that the policy-gradient engine trains them in one batched problem.

    Parameters
    ----------
    system : systems.ControlSystem
    jobs : sequence of (poles, seed)
    method : str
        A registered method (:func:`koopman_place.registry.available_methods`).
    sn_fits : dict, optional
        ``seed -> AutoencoderFit`` (one fit each) to reuse instead of fitting
        SN again (koopman and sn); fits made here are added to it.
    **options
        See :class:`DesignOptions`.

    Returns
    -------
    list of PolePlacementController
    """
    system = _check_plant(system)
    spec = _check_method(method, system)
    opts = options if isinstance(options, DesignOptions) else DesignOptions.from_kwargs(**options)
    opts.validate()
    try:
        jobs = list(jobs)
        pairs = [tuple(job) for job in jobs]
    except TypeError:
        raise TypeError(f"jobs must be a sequence of (poles, seed) pairs, got {jobs!r}") from None
    if any(len(job) != 2 for job in pairs):
        raise ValueError("jobs must be a sequence of (poles, seed) pairs")
    jobs = [(check_poles(p, name="poles"), _check_seed(s)) for p, s in pairs]
    for p, _ in jobs:
        warn_unstable(p, "poles", stacklevel=4)
    if not jobs:
        raise ValueError("jobs must not be empty")
    K = len(jobs[0][0])
    if any(len(p) != K for p, _ in jobs):
        raise ValueError("all jobs of one batch need the same number of poles")
    if opts.T <= opts.delay:
        raise ValueError(f"T ({opts.T}) must exceed delay ({opts.delay})")
    # Refused here, before identification data and fits, not at the first validation.
    check_hankel_rank(K, system.n_outputs, opts.delay, opts.T)
    cache = {"sn_fits": {} if sn_fits is None else sn_fits}
    return spec.design(system, jobs, opts, cache=cache)


def design_pole_placement(system, poles, method="koopman", seed=0, **options):
    """Design a controller that places the eigenvalues of a nonlinear closed loop.

    The closed loop's eigenvalues are those that Hankel DMD measures on
    controlled runs of the real (nonlinear) plant; the design aims to bring
    them to `poles`.

    Parameters
    ----------
    system : systems.ControlSystem
        Any number of inputs, with finite input bounds.
    poles : array_like of complex
        The whole target set, closed under complex conjugation (as MATLAB's
        ``place``); its length K sets the latent dimension of the Koopman
        methods and the DMD rank. For SL on a D-dimensional measurement,
        D - K extra poles are added (``extra_poles``).
    method : str, default "koopman"
        ``"koopman"``, ``"sl"``, ``"sn"``, ``"rl"`` (the paper's four; see the
        module docstring) or any other registered method.
    seed : int, default 0
        Seeds the identification data, the initialisation, the exploration
        and the validation runs. The same seed gives the same controller.
    **options
        Protocol settings, documented in :class:`DesignOptions`: max_epochs
        (10,000), batch_size (10), lr (1e-3), gamma (0.99), sigma (None:
        sigma^2 = half the bound width), T (200), delay (5), n_validation
        (20), eval_every (20), patience (2,000), max_cond (1e8),
        n_sequences (100), pretrain_epochs (200), pretrain_patience (20),
        sn_batch_size (128), hidden (8), rl_hidden ((8, 2)), horizon (4),
        loss_weights ((1, 1, 1)), extra_poles (None), progress (False),
        callback (None).

    Returns
    -------
    PolePlacementController

    Raises
    ------
    TypeError
        For an unknown option, an option of the wrong type, a non-integer
        seed, or a system that is not a ``systems.ControlSystem``.
    ValueError
        For an unknown method, poles that are not conjugate-closed or of the
        wrong count, a multi-input system with a single-input method, a
        system without input bounds or with bounds of zero width, a seed
        outside ``[0, 2**63 - 1]``, or an option out of range.
    ControllabilityError
        (a ValueError) If the input has no effect on the dynamics.

    Warns
    -----
    UserWarning
        "unstable target" when a pole lies outside the unit circle.

    Notes
    -----
    Targets are discrete-time poles: a target outside the unit circle asks
    for an unstable closed loop; it is accepted, with a warning.

    Examples
    --------
    >>> import numpy as np, systems
    >>> from koopman_place import design_pole_placement
    >>> plant = systems.vanderpol()
    >>> lam = 0.96 * np.exp(0.2j)
    >>> ctrl = design_pole_placement(plant, [lam, np.conj(lam)], method="sl")
    >>> ctrl.F.shape
    (1, 2)
    >>> round(ctrl.evaluate(n_runs=10), 2) < 0.2
    True
    """
    return design_many(system, [(poles, seed)], method, **options)[0]
