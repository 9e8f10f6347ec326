"""The four benchmark systems of Iwata & Kawahara, with a scalar control on x2, and a two-input plant.

:data:`PAPER_SYSTEMS` names the paper's four; :data:`SYSTEMS` holds every
named plant (the paper's and :func:`coupled_oscillators`, two inputs).
"""

import casadi as ca

from .core import ControlSystem

__all__ = ["vanderpol", "fitzhugh_nagumo", "duffing", "rossler", "coupled_oscillators",
           "paper_systems", "SYSTEMS", "PAPER_SYSTEMS"]

_VARIANTS = ("standard", "printed")

# RK4 steps per dt = 0.1 for the fast path. Chosen so that runs under uniform
# random control at the full input bound (the hardest case: the identification
# data) stay within about 3e-7 of CVODES over 200 steps; the chaotic, spiking
# Rossler attractor needs the most.
_RK4_SUBSTEPS = {"vanderpol": 14, "fitzhugh_nagumo": 8, "duffing": 12, "rossler": 40,
                 "coupled_oscillators": 16}


def _params(defaults, overrides, name):
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise TypeError(f"{name}() got unknown parameter(s) {sorted(unknown)}; "
                        f"its parameters are {sorted(defaults)}")
    p = dict(defaults)
    p.update(overrides)
    return p


def _check_variant(variant, name):
    if variant not in _VARIANTS:
        raise ValueError(f"{name}: variant must be one of {_VARIANTS}, got {variant!r}")


def _build(name, n, make_rhs, p, variant, state_bound, input_bound, initial_state, system_kw,
           n_inputs=1):
    if system_kw["rk4_substeps"] is None:
        system_kw["rk4_substeps"] = _RK4_SUBSTEPS[name]
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", n_inputs)
    kw = dict(state_bounds=(-state_bound, state_bound), input_bounds=(-input_bound, input_bound),
              initial_state=initial_state, name=name)
    kw.update(system_kw)
    plant = ControlSystem(states=x, inputs=u, rhs=make_rhs(x, u[0] if n_inputs == 1 else u, p),
                          **kw)
    plant.parameters = p
    plant.variant = variant
    return plant


def vanderpol(variant="standard", *, dt=0.1, noise_std=1e-2, initial_state=((-2, -2), (2, 2)),
              rk4_substeps=None, integrator_options=None, **params):
    """Van der Pol oscillator with control on x2.

    ``x1' = x2``, ``x2' = a x2 (1 - x1^2) - b x1 + u``, with ``a = b = 1``,
    ``x in [-10, 10]``, ``u in [-5, 5]``. The paper prints the standard form,
    so ``variant="printed"`` is the same system.

    Parameters
    ----------
    variant : {"standard", "printed"}
    dt, noise_std : float
        Sample time and measurement noise std (decision D1 of the README: dt = 0.1 s).
    initial_state : pair
        Box of initial states (decision D4 of the README): ``[-2, 2]^2``, around the limit cycle.
    rk4_substeps : int, optional
        RK4 steps per `dt` of the fast path (default: 14 for this system).
    integrator_options : dict, optional
        CVODES options, see :class:`ControlSystem`.
    **params
        ``a``, ``b``.

    Examples
    --------
    >>> import systems
    >>> plant = systems.vanderpol(a=2.0)
    >>> plant.n_states, plant.input_bounds[1]
    (2, array([5.]))
    """
    _check_variant(variant, "vanderpol")
    p = _params({"a": 1.0, "b": 1.0}, params, "vanderpol")

    def rhs(x, u, p):
        return ca.vertcat(x[1], p["a"] * x[1] * (1 - x[0] ** 2) - p["b"] * x[0] + u)
    return _build("vanderpol", 2, rhs, p, variant, 10.0, 5.0, initial_state,
                  dict(dt=dt, noise_std=noise_std, rk4_substeps=rk4_substeps,
                       integrator_options=integrator_options))


def fitzhugh_nagumo(variant="standard", *, dt=0.1, noise_std=1e-2,
                    initial_state=((-2, -1), (2, 2)), rk4_substeps=None,
                    integrator_options=None, **params):
    """FitzHugh-Nagumo neuron model with control on x2.

    Standard (textbook, FitzHugh 1955 / Nagumo 1962):
    ``x1' = x1 - x1^3/3 - x2 + I``, ``x2' = c (x1 + a - b x2) + u``.
    ``variant="printed"`` uses the paper's printed ``c (x1 - a - b x2)``,
    which settles at a fixed point instead of oscillating (decision D2 of the README).
    ``a = 0.7, b = 0.8, c = 0.08, I = 0.8``; ``x in [-10, 10]``, ``u in [-5, 5]``.
    Initial states: ``[-2, 2] x [-1, 2]``, around the limit cycle. Other
    keywords as in :func:`vanderpol` (8 RK4 substeps by default).

    Examples
    --------
    >>> import systems
    >>> systems.fitzhugh_nagumo(variant="printed").variant
    'printed'
    """
    _check_variant(variant, "fitzhugh_nagumo")
    p = _params({"a": 0.7, "b": 0.8, "c": 0.08, "I": 0.8}, params, "fitzhugh_nagumo")
    sign = 1.0 if variant == "standard" else -1.0

    def rhs(x, u, p):
        return ca.vertcat(x[0] - x[0] ** 3 / 3 - x[1] + p["I"],
                          p["c"] * (x[0] + sign * p["a"] - p["b"] * x[1]) + u)
    return _build("fitzhugh_nagumo", 2, rhs, p, variant, 10.0, 5.0, initial_state,
                  dict(dt=dt, noise_std=noise_std, rk4_substeps=rk4_substeps,
                       integrator_options=integrator_options))


def duffing(variant="standard", *, dt=0.1, noise_std=1e-2, initial_state=((-2, -2), (2, 2)),
            rk4_substeps=None, integrator_options=None, **params):
    """Damped Duffing oscillator with control on x2.

    ``x1' = x2``, ``x2' = b x1 - a x1^3 - c x2 + u`` with ``a = 1, b = -1,
    c = 0.5``; ``x in [-5, 5]``, ``u in [-10, 10]``. The paper prints the
    standard form, so ``variant="printed"`` is the same system. Initial
    states: ``[-2, 2]^2``. Other keywords as in :func:`vanderpol` (12 RK4
    substeps by default).

    Examples
    --------
    >>> import systems
    >>> systems.duffing().state_bounds[0]
    array([-5., -5.])
    """
    _check_variant(variant, "duffing")
    p = _params({"a": 1.0, "b": -1.0, "c": 0.5}, params, "duffing")

    def rhs(x, u, p):
        return ca.vertcat(x[1], p["b"] * x[0] - p["a"] * x[0] ** 3 - p["c"] * x[1] + u)
    return _build("duffing", 2, rhs, p, variant, 5.0, 10.0, initial_state,
                  dict(dt=dt, noise_std=noise_std, rk4_substeps=rk4_substeps,
                       integrator_options=integrator_options))


def rossler(variant="standard", *, dt=0.1, noise_std=1e-2,
            initial_state=((-5, -5, 0), (5, 5, 2)), rk4_substeps=None,
            integrator_options=None, **params):
    """Rossler system with control on x2.

    Standard: ``x1' = -x2 - x3``, ``x2' = x1 + a x2 + u``,
    ``x3' = b + x3 (x1 - c)``. ``variant="printed"`` uses the paper's printed
    ``x1' = -x2 - x1``, ``x2' = x1 - a x2 + u``, ``x3' = b + x1 x3 - c x3``,
    which is not chaotic (decision D3 of the README). ``a = b = 0.2, c = 5.7``;
    ``x in [-20, 20]``, ``u in [-10, 10]``. Initial states:
    ``[-5, 5]^2 x [0, 2]``, below the attractor's x3 spikes. Other keywords
    as in :func:`vanderpol` (40 RK4 substeps by default: the spiking
    attractor needs them to stay within 1e-6 of CVODES).

    Examples
    --------
    >>> import systems
    >>> systems.rossler().n_states
    3
    """
    _check_variant(variant, "rossler")
    p = _params({"a": 0.2, "b": 0.2, "c": 5.7}, params, "rossler")

    if variant == "standard":
        def rhs(x, u, p):
            return ca.vertcat(-x[1] - x[2], x[0] + p["a"] * x[1] + u, p["b"] + x[2] * (x[0] - p["c"]))
    else:
        def rhs(x, u, p):
            return ca.vertcat(-x[1] - x[0], x[0] - p["a"] * x[1] + u, p["b"] + x[0] * x[2] - p["c"] * x[2])
    return _build("rossler", 3, rhs, p, variant, 20.0, 10.0, initial_state,
                  dict(dt=dt, noise_std=noise_std, rk4_substeps=rk4_substeps,
                       integrator_options=integrator_options))


def coupled_oscillators(variant="standard", *, dt=0.1, noise_std=1e-2,
                        initial_state=((-2, -2, -2, -2), (2, 2, 2, 2)), rk4_substeps=None,
                        integrator_options=None, **params):
    """Two Van der Pol oscillators coupled by a spring, each with its own actuator (two inputs).

    ``x1' = x2``, ``x2' = a x2 (1 - x1^2) - b x1 + c (x3 - x1) + u1``,
    ``x3' = x4``, ``x4' = a x4 (1 - x3^2) - b x3 + c (x1 - x3) + u2``, with
    ``a = b = 1`` and the coupling ``c = 0.5``; ``x in [-10, 10]^4``,
    ``u in [-5, 5]^2``. Not one of the paper's systems (it has no
    ``"printed"`` form, which is accepted and is the same system): the
    multi-input benchmark of the methods that place poles with
    :func:`koopman_place.place`. Initial states: ``[-2, 2]^4``. Other
    keywords as in :func:`vanderpol` (16 RK4 substeps by default).

    Parameters
    ----------
    variant : {"standard", "printed"}
    dt, noise_std : float
        Sample time and measurement noise std.
    initial_state : pair
        Box of initial states.
    rk4_substeps : int, optional
        RK4 steps per `dt` of the fast path (default: 16 for this system).
    integrator_options : dict, optional
        CVODES options, see :class:`ControlSystem`.
    **params
        ``a``, ``b``, ``c``.

    Examples
    --------
    >>> import systems
    >>> plant = systems.coupled_oscillators(c=1.0)
    >>> plant.n_states, plant.n_inputs, plant.n_outputs
    (4, 2, 4)
    >>> plant.input_bounds[1]
    array([5., 5.])
    """
    _check_variant(variant, "coupled_oscillators")
    p = _params({"a": 1.0, "b": 1.0, "c": 0.5}, params, "coupled_oscillators")

    def rhs(x, u, p):
        return ca.vertcat(x[1], p["a"] * x[1] * (1 - x[0] ** 2) - p["b"] * x[0]
                          + p["c"] * (x[2] - x[0]) + u[0],
                          x[3], p["a"] * x[3] * (1 - x[2] ** 2) - p["b"] * x[2]
                          + p["c"] * (x[0] - x[2]) + u[1])
    return _build("coupled_oscillators", 4, rhs, p, variant, 10.0, 5.0, initial_state,
                  dict(dt=dt, noise_std=noise_std, rk4_substeps=rk4_substeps,
                       integrator_options=integrator_options), n_inputs=2)


#: Names of the paper's four systems (Table 1), in its order.
PAPER_SYSTEMS = ("vanderpol", "fitzhugh_nagumo", "duffing", "rossler")

SYSTEMS = {"vanderpol": vanderpol, "fitzhugh_nagumo": fitzhugh_nagumo,
           "duffing": duffing, "rossler": rossler, "coupled_oscillators": coupled_oscillators}


def paper_systems(variant="standard", **kwargs):
    """The four paper systems as a dict ``name -> ControlSystem``."""
    return {name: SYSTEMS[name](variant, **kwargs) for name in PAPER_SYSTEMS}
