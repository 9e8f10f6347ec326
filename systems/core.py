"""Controlled nonlinear systems defined symbolically with CasADi."""

import numbers

import casadi as ca
import numpy as np

from .linearization import LinearizationMixin, OperatingPoint

__all__ = ["ControlSystem", "OperatingPoint", "SimulationError"]


class SimulationError(RuntimeError):
    """A simulation went non-finite (diverging or NaN dynamics) or its integrator failed.

    Attributes
    ----------
    run : int or None
        Index of the first offending run (None when the integrator does not say).
    step : int or None
        Sample step ``t`` whose advance to ``t + 1`` failed.
    """

    def __init__(self, message, run=None, step=None):
        super().__init__(message)
        self.run, self.step = run, step


def _as_bounds(bounds, size, name, allow_none=True):
    """Return a checked pair ``(lo, hi)`` of float arrays of length `size`."""
    if bounds is None:
        if not allow_none:
            raise ValueError(f"{name} is required")
        return np.full(size, -np.inf), np.full(size, np.inf)
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair (lo, hi), got {bounds!r}") from None
    try:
        lo = np.broadcast_to(np.asarray(lo, dtype=float), (size,)).copy()
        hi = np.broadcast_to(np.asarray(hi, dtype=float), (size,)).copy()
    except ValueError:
        raise ValueError(
            f"{name}: lo and hi must be scalars or arrays of length {size}, "
            f"got shapes {np.shape(lo)} and {np.shape(hi)}") from None
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError(f"{name} contains NaN")
    if (lo > hi).any():
        bad = np.flatnonzero(lo > hi)
        raise ValueError(f"{name}: lo > hi at element(s) {bad.tolist()} "
                         f"(lo={lo[bad].tolist()}, hi={hi[bad].tolist()})")
    return lo, hi


def _as_symbol_vector(sym, name):
    if not isinstance(sym, (ca.SX, ca.MX)):
        raise TypeError(f"{name} must be a CasADi SX or MX symbol, got {type(sym).__name__}")
    if not sym.is_valid_input():
        raise TypeError(f"{name} must be purely symbolic (ca.SX.sym), not an expression")
    if sym.size2() != 1:
        raise ValueError(f"{name} must be a column vector, got shape {sym.shape}")
    if sym.size1() == 0:
        raise ValueError(f"{name} must hold at least one symbol, got shape {sym.shape}")
    return sym


def _as_output(output):
    if isinstance(output, (list, tuple)):
        if not output:
            raise ValueError("output must hold at least one expression, got an empty sequence")
        try:
            output = ca.vertcat(*output)
        except Exception:
            raise TypeError(f"output must be a CasADi expression or a list of them, got "
                            f"{[type(o).__name__ for o in output]}") from None
    if not isinstance(output, (ca.SX, ca.MX)):
        raise TypeError(f"output must be a CasADi expression of the states (or a list of them), "
                        f"got {type(output).__name__}")
    if output.size2() != 1 or output.size1() == 0:
        raise ValueError(f"output must be a column vector, got shape {output.shape}")
    return output


class ControlSystem(LinearizationMixin):
    """A controlled ODE ``x' = f(x, u)`` with measurements ``y = h(x) + noise``.

    The system is defined with CasADi symbols and sampled with a zero-order
    hold on the control over `dt`. The reference simulator is CVODES through
    :func:`casadi.integrator`, batched over runs with :meth:`casadi.Function.map`.
    Controls are clipped to `input_bounds` before they are applied, and the
    state is clipped to `state_bounds` after every step.

    Parameters
    ----------
    states : casadi.SX
        State symbols, shape ``(n, 1)``.
    inputs : casadi.SX
        Input symbols, shape ``(J, 1)``.
    rhs : casadi.SX
        Right-hand side ``f(x, u)``, an expression of `states` and `inputs`
        with shape ``(n, 1)``.
    output : casadi.SX or list of casadi.SX, optional
        Measurement function ``h(x)`` of shape ``(D, 1)`` (a list of scalar
        expressions is stacked). Identity by default.
    state_bounds, input_bounds : pair of float or array_like, optional
        ``(lo, hi)``; scalars apply to every element. ``None`` means unbounded.
    initial_state : pair of float or array_like, optional
        Box ``(lo, hi)`` from which initial states are drawn uniformly; it
        must lie inside the state bounds. By default the state bounds.
    dt : float, default 0.1
        Sample time of the zero-order hold [s].
    noise_std : float, default 1e-2
        Standard deviation of the additive Gaussian measurement noise.
    name : str, default "system"
    rk4_substeps : int, default 10
        RK4 steps per sample time in the fast fixed-step discretisation
        (:meth:`rk4_function`), used by the training engine. Choose it so that
        the fixed-step runs agree with CVODES well below the noise level.
    integrator_options : dict, optional
        Options for the CVODES integrator. Default ``abstol = reltol = 1e-12``,
        tight enough to agree with a high-order reference to about 1e-8 over
        200 steps (1e-10 leaves errors of 1e-6).

    Examples
    --------
    A damped pendulum with a torque input:

    >>> import casadi as ca
    >>> import systems
    >>> x = ca.SX.sym("x", 2); u = ca.SX.sym("u", 1)
    >>> xdot = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.2 * x[1] + u)
    >>> plant = systems.ControlSystem(states=x, inputs=u, rhs=xdot,
    ...                               state_bounds=(-10, 10), input_bounds=(-2, 2),
    ...                               initial_state=(-1, 1), name="pendulum")
    >>> Y, U = plant.random_control_data(n_sequences=3, T=50, seed=0)
    >>> Y.shape, U.shape
    ((3, 50, 2), (3, 49, 1))
    """

    def __init__(self, states, inputs, rhs, output=None, state_bounds=None,
                 input_bounds=None, initial_state=None, dt=0.1, noise_std=1e-2,
                 name="system", rk4_substeps=10, integrator_options=None):
        self.states = _as_symbol_vector(states, "states")
        self.inputs = _as_symbol_vector(inputs, "inputs")
        if not isinstance(rhs, (ca.SX, ca.MX)):
            try:
                rhs = ca.vertcat(*rhs) if isinstance(rhs, (list, tuple)) else ca.SX(rhs)
            except Exception:
                raise TypeError(f"rhs must be a CasADi expression, got {type(rhs).__name__}") from None
        if rhs.shape != self.states.shape:
            raise ValueError(f"rhs has shape {rhs.shape} but states has shape {self.states.shape}: "
                             f"the right-hand side must have one entry per state")
        self.rhs = rhs
        output = self.states if output is None else _as_output(output)
        self.output = output
        bad = set(ca.symvar(ca.vertcat(rhs))) - set(ca.symvar(ca.vertcat(self.states, self.inputs)))
        if bad:
            raise ValueError(f"rhs depends on symbols that are neither states nor inputs: "
                             f"{sorted(str(s) for s in bad)}")
        bad = set(ca.symvar(ca.vertcat(output))) - set(ca.symvar(self.states))
        if bad:
            raise ValueError(f"output may depend on the states only, not on {sorted(str(s) for s in bad)}")

        if not isinstance(dt, numbers.Real) or isinstance(dt, bool):
            raise TypeError(f"dt must be a real number, got {type(dt).__name__}")
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be positive and finite, got {dt}")
        self.dt = float(dt)
        if not isinstance(noise_std, numbers.Real) or not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std!r}")
        self.noise_std = float(noise_std)
        self.name = str(name)
        if (isinstance(rk4_substeps, bool) or not isinstance(rk4_substeps, numbers.Integral)
                or rk4_substeps < 1):
            raise ValueError(f"rk4_substeps must be a positive integer, got {rk4_substeps!r}")
        self.rk4_substeps = int(rk4_substeps)

        self.state_bounds = _as_bounds(state_bounds, self.n_states, "state_bounds")
        self.input_bounds = _as_bounds(input_bounds, self.n_inputs, "input_bounds")
        if initial_state is None:
            initial_state = self.state_bounds
        self.initial_state = _as_bounds(initial_state, self.n_states, "initial_state")
        slo, shi = self.state_bounds
        ilo, ihi = self.initial_state
        outside = (ilo < slo) | (ihi > shi)
        if outside.any():
            bad = np.flatnonzero(outside).tolist()
            raise ValueError(f"initial_state must lie inside state_bounds: at state(s) {bad} the "
                             f"box [{ilo[bad].tolist()}, {ihi[bad].tolist()}] leaves "
                             f"[{slo[bad].tolist()}, {shi[bad].tolist()}]")
        if integrator_options is not None and not isinstance(integrator_options, dict):
            raise TypeError(f"integrator_options must be a dict, got "
                            f"{type(integrator_options).__name__}")

        self.integrator_options = {"abstol": 1e-12, "reltol": 1e-12}
        if integrator_options:
            self.integrator_options.update(integrator_options)

        self._rhs_fun = ca.Function("f", [self.states, self.inputs], [self.rhs], ["x", "u"], ["xdot"])
        self._output_fun = ca.Function("h", [self.states], [self.output], ["x"], ["y"])
        dae = {"x": self.states, "p": self.inputs, "ode": self.rhs}
        self._cvodes = ca.integrator("cvodes_step", "cvodes", dae, 0.0, self.dt,
                                     self.integrator_options)
        self._cvodes_maps = {}
        self._output_maps = {}

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self):
        """Number of states ``n``."""
        return self.states.size1()

    @property
    def n_inputs(self):
        """Number of inputs ``J``."""
        return self.inputs.size1()

    @property
    def n_outputs(self):
        """Number of measurements ``D``."""
        return self.output.size1()

    @property
    def has_input_bounds(self):
        """True when every input has a finite bound on both sides."""
        return bool(np.isfinite(self.input_bounds[0]).all() and np.isfinite(self.input_bounds[1]).all())

    @property
    def has_state_bounds(self):
        """True when every state has a finite bound on both sides."""
        return bool(np.isfinite(self.state_bounds[0]).all() and np.isfinite(self.state_bounds[1]).all())

    def input_has_no_effect(self):
        """True when ``df/du`` is identically zero (symbolically): the input cannot act.

        Such a plant can be simulated, but no controller can move its poles.
        """
        if not ca.depends_on(self.rhs, self.inputs):
            return True
        jac = ca.jacobian(self.rhs, self.inputs)
        return all(ca.simplify(jac[i]).is_zero() for i in range(jac.numel()))

    def __repr__(self):
        return (f"ControlSystem(name={self.name!r}, n_states={self.n_states}, "
                f"n_inputs={self.n_inputs}, n_outputs={self.n_outputs}, dt={self.dt}, "
                f"noise_std={self.noise_std})")

    # ---------------------------------------------------------- CasADi pieces
    def rhs_function(self):
        """CasADi function ``(x, u) -> x'`` of the continuous-time dynamics."""
        return self._rhs_fun

    def output_function(self):
        """CasADi function ``x -> h(x)`` of the noise-free measurement."""
        return self._output_fun

    def rk4_function(self, substeps=None):
        """Fixed-step RK4 discretisation ``(x, u) -> x[t+1]`` as a CasADi SX function.

        The control is clipped to its bound, held over `dt` and integrated
        with `substeps` classical Runge-Kutta steps; the result is clipped to
        the state bound, exactly as in :meth:`step`, except that a non-finite
        result (diverging or NaN dynamics) comes out as NaN rather than as the
        bound, so that callers can detect it. CVODES (:meth:`step`)
        stays the reference; this function is the fast path.

        Parameters
        ----------
        substeps : int, optional
            Number of RK4 steps per sample time; `rk4_substeps` by default.

        Returns
        -------
        casadi.Function
            ``F(x, u)`` with ``x`` of shape ``(n, 1)`` and ``u`` of shape ``(J, 1)``.
        """
        x = ca.SX.sym("x", self.n_states)
        u = ca.SX.sym("u", self.n_inputs)
        x_next = self.rk4_expression(x, u, substeps)
        return ca.Function("rk4_step", [x, u], [x_next], ["x", "u"], ["x_next"])

    def rk4_expression(self, x, u, substeps=None, clip_states=True, clip_inputs=True):
        """Symbolic RK4 step with input and state clipping; see :meth:`rk4_function`.

        ``clip_states=False`` (``clip_inputs=False``) leaves out the state
        (input) clipping, e.g. for a surrogate derivative of the step.
        """
        if substeps is None:
            substeps = self.rk4_substeps
        if not isinstance(substeps, numbers.Integral) or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        if clip_inputs:
            u = self._clip_symbolic(u, *self.input_bounds)
        f = self._rhs_fun
        h = self.dt / substeps
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not clip_states:
            return x
        return self._clip_symbolic(x, *self.state_bounds, keep_nonfinite=True)

    @staticmethod
    def _clip_symbolic(v, lo, hi, keep_nonfinite=False):
        out = []
        for i in range(v.size1()):
            raw = e = v[i]
            if np.isfinite(lo[i]):
                e = ca.fmax(e, lo[i])
            if np.isfinite(hi[i]):
                e = ca.fmin(e, hi[i])
            if keep_nonfinite and e is not raw:
                # fmin/fmax turn NaN and inf into the bound and would hide a
                # diverging step; NaN is what the simulators look for.
                e = ca.if_else(ca.fabs(raw) < np.inf, e, np.nan)
            out.append(e)
        return ca.vertcat(*out)

    # ------------------------------------------------------------ validation
    def _check_states(self, x, name="x0"):
        if isinstance(x, (str, bytes)):
            raise TypeError(f"{name} must be numeric, got {type(x).__name__}")
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be an array of numbers, got {type(x).__name__}") from None
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.n_states or x.shape[0] == 0:
            raise ValueError(f"{name} must have shape (N, {self.n_states}) or ({self.n_states},), "
                             f"got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"{name} contains non-finite values")
        lo, hi = self.state_bounds
        outside = (x < lo) | (x > hi)
        if outside.any():
            r, i = (int(v) for v in np.argwhere(outside)[0])
            raise ValueError(f"{name} lies outside the state bounds: {name}[{r}, {i}] = "
                             f"{x[r, i]} is not in [{lo[i]}, {hi[i]}]")
        return x

    def _check_controls(self, u, n_runs, name="U"):
        u = np.asarray(u, dtype=float)
        if u.ndim == 2 and n_runs == 1:
            u = u[None]
        if u.ndim != 3 or u.shape[0] != n_runs or u.shape[2] != self.n_inputs:
            raise ValueError(f"{name} must have shape (N, T-1, J) = ({n_runs}, T-1, {self.n_inputs}), "
                             f"got {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"{name} contains non-finite values")
        return u

    @staticmethod
    def _rng(seed):
        if isinstance(seed, np.random.Generator):
            return seed
        return np.random.default_rng(seed)

    # ------------------------------------------------------------ simulation
    def clip_input(self, u):
        """Clip controls ``(..., J)`` to the input bound."""
        return np.clip(u, self.input_bounds[0], self.input_bounds[1])

    def clip_state(self, x):
        """Clip states ``(..., n)`` to the state bound."""
        return np.clip(x, self.state_bounds[0], self.state_bounds[1])

    def measure(self, X, seed=None, noise=True):
        """Measurements ``h(X) + noise`` for states ``(N, T, n)`` -> ``(N, T, D)``.

        The noise is ``noise_std * rng.standard_normal((N, T, D))``, drawn in
        one call, so a generator in a given state always gives the same noise.
        """
        X = np.asarray(X, dtype=float)
        lead = X.shape[:-1]
        flat = X.reshape(-1, self.n_states)
        Y = self._output_batch(flat).reshape(*lead, self.n_outputs)
        if noise and self.noise_std > 0:
            Y = Y + self.noise_std * self._rng(seed).standard_normal(Y.shape)
        return Y

    def measurement_noise(self, rng, n_runs, T, out=None):
        """Draw the measurement noise of `n_runs` runs of `T` samples, ``(N, T, D)``.

        `out`, a C-contiguous float64 array of that shape, receives the
        noise (the same numbers) instead of a new array.
        """
        shape = (n_runs, T, self.n_outputs)
        if out is None:
            if self.noise_std == 0:
                return np.zeros(shape)
            return self.noise_std * rng.standard_normal(shape)
        if out.shape != shape or out.dtype != np.float64:
            raise ValueError(f"out must be a float64 array of shape {shape}, got "
                             f"{out.dtype} {out.shape}")
        if self.noise_std == 0:
            out.fill(0.0)
            return out
        rng.standard_normal(out=out)
        out *= self.noise_std
        return out

    def _output_batch(self, x):
        if self.output is self.states:
            return np.array(x, dtype=float)
        n = x.shape[0]
        if n not in self._output_maps:
            self._output_maps[n] = self._output_fun.map(n)
        return np.asarray(self._output_maps[n](x.T)).T.reshape(n, self.n_outputs)

    def step(self, x, u):
        """Advance N runs by one sample time with CVODES, in one call.

        Parameters
        ----------
        x : array_like, shape (N, n)
        u : array_like, shape (N, J)
            Clipped to the input bound before it is applied.

        Returns
        -------
        numpy.ndarray, shape (N, n)
            The next states, clipped to the state bound.
        """
        x = self._check_states(x, "x")
        u = np.asarray(u, dtype=float)
        if u.shape != (x.shape[0], self.n_inputs):
            raise ValueError(f"u must have shape ({x.shape[0]}, {self.n_inputs}), got {np.shape(u)}")
        if not np.isfinite(u).all():
            raise ValueError("u contains non-finite values")
        return self._step(x, self.clip_input(u))

    def _step(self, x, u, t=None):
        n = x.shape[0]
        at = "" if t is None else f" at step {t} (t = {t} -> {t + 1})"
        F = self._cvodes_maps.get(n)
        if F is None:
            F = self._cvodes_maps[n] = self._cvodes.map(n)
        try:
            xf = np.asarray(F(x0=x.T, p=u.T)["xf"]).reshape(self.n_states, n).T
        except RuntimeError as exc:
            run = self._first_failing_run(x, u)
            which = f"in one of {n} run(s)" if run is None else f"in run {run}"
            raise SimulationError(
                f"CVODES failed to integrate {self.name!r}{at} {which} "
                f"(diverging or non-finite dynamics?): {str(exc).splitlines()[-1][:300]}",
                run=run, step=t) from None
        bad = ~np.isfinite(xf).all(axis=1)
        if bad.any():
            r = int(np.argmax(bad))
            raise SimulationError(f"the state of {self.name!r} went non-finite in run {r}{at} "
                                  f"(diverging or NaN dynamics)", run=r, step=t)
        return self.clip_state(xf)

    def _first_failing_run(self, x, u):
        """On the error path only: integrate run by run to name the one CVODES fails on."""
        for r in range(x.shape[0]):
            try:
                xf = np.asarray(self._cvodes(x0=x[r], p=u[r])["xf"], dtype=float)
            except RuntimeError:
                return r
            if not np.isfinite(xf).all():
                return r
        return None

    def sample_initial_states(self, n_runs, seed=None):
        """Draw `n_runs` initial states uniformly from the initial-state box, ``(N, n)``."""
        lo, hi = self.initial_state
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"system {self.name!r} has an unbounded initial-state box; "
                             f"pass initial_state=(lo, hi) or give x0 explicitly")
        return self._rng(seed).uniform(lo, hi, size=(int(n_runs), self.n_states))

    def simulate(self, x0, U, seed=0, noise=True):
        """Open-loop simulation under zero-order-hold controls.

        Parameters
        ----------
        x0 : array_like, shape (N, n)
        U : array_like, shape (N, T-1, J)
        seed : int or numpy.random.Generator, default 0
            Seeds the measurement noise.
        noise : bool, default True

        Returns
        -------
        Y : numpy.ndarray, shape (N, T, D)
            Noisy measurements.
        X : numpy.ndarray, shape (N, T, n)
            True (clipped) states.

        Examples
        --------
        >>> import numpy as np, systems
        >>> plant = systems.vanderpol()
        >>> Y, X = plant.simulate(np.array([[1.0, 0.0]]), np.zeros((1, 99, 1)), seed=0)
        >>> Y.shape, X.shape
        ((1, 100, 2), (1, 100, 2))
        """
        x0 = self._check_states(x0)
        U = self._check_controls(U, x0.shape[0])
        N, T = x0.shape[0], U.shape[1] + 1
        X = np.empty((N, T, self.n_states))
        X[:, 0] = x0
        Uc = self.clip_input(U)
        for t in range(T - 1):
            X[:, t + 1] = self._step(X[:, t], Uc[:, t], t)
        Y = self._output_batch(X.reshape(-1, self.n_states)).reshape(N, T, self.n_outputs)
        if noise:
            Y = Y + self.measurement_noise(self._rng(seed), N, T)
        return Y, X

    def rollout(self, policy, x0, T=200, seed=0, noise=True):
        """Closed-loop simulation with a state-feedback policy on the measurements.

        Parameters
        ----------
        policy : callable
            Maps measurements ``(N, D)`` to controls ``(N, J)``.
        x0 : array_like, shape (N, n)
        T : int, default 200
            Number of samples; the policy is called ``T - 1`` times.
        seed : int or numpy.random.Generator, default 0
            Seeds the measurement noise, drawn as in :meth:`simulate`.
        noise : bool, default True

        Returns
        -------
        Y : numpy.ndarray, shape (N, T, D)
        U : numpy.ndarray, shape (N, T-1, J)
            The controls as applied, after clipping.
        X : numpy.ndarray, shape (N, T, n)
        """
        if not callable(policy):
            raise TypeError(f"policy must be callable, got {type(policy).__name__}")
        x0 = self._check_states(x0)
        T = self._check_T(T)
        N = x0.shape[0]
        E = self.measurement_noise(self._rng(seed), N, T) if noise else np.zeros((N, T, self.n_outputs))
        X = np.empty((N, T, self.n_states))
        Y = np.empty((N, T, self.n_outputs))
        U = np.empty((N, T - 1, self.n_inputs))
        X[:, 0] = x0
        for t in range(T):
            Y[:, t] = self._output_batch(X[:, t]) + E[:, t]
            if t == T - 1:
                break
            u = np.asarray(policy(Y[:, t]), dtype=float).reshape(N, -1)
            if u.shape != (N, self.n_inputs):
                raise ValueError(f"policy returned controls of shape {u.shape}, "
                                 f"expected ({N}, {self.n_inputs})")
            if not np.isfinite(u).all():
                raise ValueError(f"policy returned non-finite controls at step {t}")
            U[:, t] = self.clip_input(u)
            X[:, t + 1] = self._step(X[:, t], U[:, t], t)
        return Y, U, X

    @staticmethod
    def _check_T(T):
        if not isinstance(T, numbers.Integral) or isinstance(T, bool) or T < 2:
            raise ValueError(f"T must be an integer >= 2, got {T!r}")
        return int(T)

    def random_control_data(self, n_sequences=100, T=200, seed=0):
        """Measurements under uniform random control within the input bound.

        This is the identification data of the SL and SN methods. Initial
        states come from the initial-state box; draws are made in the order
        initial states, controls, measurement noise, from one generator.

        Parameters
        ----------
        n_sequences : int, default 100
        T : int, default 200
        seed : int or numpy.random.Generator, default 0

        Returns
        -------
        Y : numpy.ndarray, shape (n_sequences, T, D)
        U : numpy.ndarray, shape (n_sequences, T-1, J)
        """
        if not isinstance(n_sequences, numbers.Integral) or n_sequences < 1:
            raise ValueError(f"n_sequences must be a positive integer, got {n_sequences!r}")
        T = self._check_T(T)
        if not self.has_input_bounds:
            raise ValueError(f"system {self.name!r} has no finite input bounds, "
                             f"so uniform random control is undefined")
        rng = self._rng(seed)
        x0 = self.sample_initial_states(n_sequences, rng)
        lo, hi = self.input_bounds
        U = rng.uniform(lo, hi, size=(n_sequences, T - 1, self.n_inputs))
        Y, _ = self.simulate(x0, U, seed=rng)
        return Y, U
