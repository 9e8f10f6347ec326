"""Equilibria, operating points and linearisation of a :class:`~systems.ControlSystem`.

A mixin of :class:`systems.ControlSystem`: it uses the plant's CasADi
symbols (``states``, ``inputs``, ``rhs``, ``output``), bounds and sample time.
"""

import numbers
import typing

import casadi as ca
import numpy as np

__all__ = ["LinearizationMixin", "OperatingPoint"]


class OperatingPoint(typing.NamedTuple):
    """An operating point ``(x, u)`` and the rule that chose it (``"origin"`` or ``"natural"``)."""

    x: np.ndarray
    u: np.ndarray
    rule: str


class LinearizationMixin:
    """Equilibria, operating points (decision D9 of the README) and ZOH linearisation."""

    # --------------------------------------------------------- linearisation
    def _jacobian_functions(self):
        fun = getattr(self, "_jac_fun", None)
        if fun is None:
            fun = self._jac_fun = ca.Function(
                "jac_f", [self.states, self.inputs],
                [ca.jacobian(self.rhs, self.states), ca.jacobian(self.rhs, self.inputs)],
                ["x", "u"], ["A", "B"])
        return fun

    def _check_point(self, x, u):
        x = np.asarray(x, dtype=float).ravel() if x is not None else np.zeros(self.n_states)
        if x.shape != (self.n_states,):
            raise ValueError(f"x_e must have shape ({self.n_states},), got {np.shape(x)}")
        u = np.asarray(u, dtype=float).ravel() if u is not None else np.zeros(self.n_inputs)
        if u.shape != (self.n_inputs,):
            raise ValueError(f"u_e must have shape ({self.n_inputs},), got {np.shape(u)}")
        if not (np.isfinite(x).all() and np.isfinite(u).all()):
            raise ValueError("x_e and u_e must be finite")
        return x, u

    def _f(self, x, u):
        return np.asarray(self._rhs_fun(x, u), dtype=float).ravel()

    def _newton_state(self, x, u, tol, max_iter):
        """Damped Newton on ``f(x, u) = 0`` in x; returns ``(x, converged)``."""
        jac = self._jacobian_functions()
        r = self._f(x, u)
        for _ in range(max_iter):
            if np.linalg.norm(r, np.inf) <= tol:
                # One more full step takes a converged iterate to rounding level.
                A = np.asarray(jac(x, u)[0], dtype=float)
                x_new = x + np.linalg.lstsq(A, -r, rcond=None)[0]
                r_new = self._f(x_new, u)
                if np.isfinite(r_new).all() and np.linalg.norm(r_new) < np.linalg.norm(r):
                    x = x_new
                return x, True
            A = np.asarray(jac(x, u)[0], dtype=float)
            step = np.linalg.lstsq(A, -r, rcond=None)[0]
            # Backtracking keeps far starts of strongly nonlinear fields from
            # jumping out of the basin they started in.
            t, norm0 = 1.0, np.linalg.norm(r)
            while t > 1e-4:
                x_new = x + t * step
                r_new = self._f(x_new, u)
                if np.isfinite(r_new).all() and np.linalg.norm(r_new) < norm0:
                    break
                t /= 2
            else:
                return x, False
            x, r = x_new, r_new
        return x, bool(np.linalg.norm(r, np.inf) <= tol)

    def equilibrium(self, u=None, x_guess=None, tol=1e-10, max_iter=100):
        """A state ``x_e`` with ``f(x_e, u) = 0``, by damped Newton iteration from `x_guess`.

        Parameters
        ----------
        u : array_like, shape (J,), optional
            The constant input; zero by default.
        x_guess : array_like, shape (n,), optional
            Starting point; the origin by default.
        tol : float, default 1e-10
            Convergence threshold on ``max |f(x, u)|``.
        max_iter : int, default 100

        Returns
        -------
        numpy.ndarray, shape (n,)

        Raises
        ------
        ValueError
            If `u` or `x_guess` has the wrong shape, or Newton's method does not
            converge from `x_guess`.

        Examples
        --------
        >>> import systems
        >>> systems.fitzhugh_nagumo().equilibrium(x_guess=[0, 0]).round(4)
        array([-0.2729,  0.5339])
        """
        x, u = self._check_point(x_guess, u)
        x_e, ok = self._newton_state(x, u, tol, max_iter)
        if not ok:
            raise ValueError(f"no equilibrium of {self.name!r} found from x_guess={x.tolist()} "
                             f"with u={u.tolist()}: Newton's method stopped at |f| = "
                             f"{np.linalg.norm(self._f(x_e, u), np.inf):.3g}")
        return x_e

    def operating_point(self, rule="auto", n_grid=5, tol=1e-9):
        """The operating point of the textbook (linearise-and-place) design.

        The rule: the origin with the constant input ``u_e`` that holds it,
        if one exists within the input bound; otherwise the natural
        equilibrium (``u = 0``) nearest the origin.

        Parameters
        ----------
        rule : {"auto", "origin", "natural"}, default "auto"
            ``"origin"`` or ``"natural"`` forces one rule (and raises if it has
            no solution); ``"auto"`` tries them in that order.
        n_grid : int, default 5
            Newton starts per state on a regular grid inside the initial-state
            box (``n_grid ** n`` starts, plus the origin) for the natural
            equilibrium.
        tol : float, default 1e-9
            A residual ``max |f|`` below this counts as an equilibrium.

        Returns
        -------
        OperatingPoint
            Named tuple ``(x, u, rule)`` with ``x`` of shape ``(n,)``, ``u`` of
            shape ``(J,)`` and ``rule`` either ``"origin"`` or ``"natural"``.

        Raises
        ------
        ValueError
            If `rule` is unknown, or no operating point is found under it.

        Notes
        -----
        The origin is held when ``f(0, u_e) = 0`` has a solution: ``u_e`` is
        found by Gauss-Newton least squares on ``u -> f(0, u)`` from ``u = 0``
        (exact in one step for input-affine plants); it is accepted if the
        residual is below `tol` and ``u_e`` lies in the input bound. The
        natural equilibrium is searched by Newton from the grid starts, and
        the converged root nearest the origin (2-norm) is taken.

        Examples
        --------
        >>> import systems
        >>> systems.vanderpol().operating_point()
        OperatingPoint(x=array([0., 0.]), u=array([0.]), rule='origin')
        >>> systems.fitzhugh_nagumo().operating_point().rule
        'natural'
        """
        if rule not in ("auto", "origin", "natural"):
            raise ValueError(f"rule must be 'auto', 'origin' or 'natural', got {rule!r}")
        if isinstance(n_grid, bool) or not isinstance(n_grid, numbers.Integral) or n_grid < 1:
            raise ValueError(f"n_grid must be a positive integer, got {n_grid!r}")
        reasons = []
        if rule in ("auto", "origin"):
            u_e, why = self._input_holding_origin(tol)
            if u_e is not None:
                return OperatingPoint(np.zeros(self.n_states), u_e, "origin")
            reasons.append(why)
            if rule == "origin":
                raise ValueError(f"the origin of {self.name!r} cannot be held: {why}")
        u0 = np.zeros(self.n_inputs)
        if not ((self.input_bounds[0] <= 0) & (0 <= self.input_bounds[1])).all():
            raise ValueError(f"u = 0 lies outside the input bound of {self.name!r}, so there is "
                             f"no natural equilibrium to linearise at ({'; '.join(reasons)})")
        lo, hi = self.initial_state
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            lo, hi = np.maximum(lo, -1.0), np.minimum(hi, 1.0)
        axes = [np.linspace(a, b, int(n_grid)) for a, b in zip(lo, hi)]
        starts = np.concatenate([np.zeros((1, self.n_states)),
                                 np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.n_states)])
        roots = []
        for x0 in starts:
            x, ok = self._newton_state(x0, u0, tol, 100)
            slo, shi = self.state_bounds
            if ok and ((slo <= x) & (x <= shi)).all():
                roots.append(x)
        if not roots:
            reasons.append(f"Newton's method from {len(starts)} starts in the initial-state box "
                           f"found no equilibrium with u = 0")
            raise ValueError(f"no operating point for {self.name!r}: {'; '.join(reasons)}")
        roots = np.array(roots)
        x_e = roots[np.argmin(np.linalg.norm(roots, axis=1))]
        return OperatingPoint(x_e, u0, "natural")

    def _input_holding_origin(self, tol):
        x0 = np.zeros(self.n_states)
        slo, shi = self.state_bounds
        if not ((slo <= 0) & (0 <= shi)).all():
            return None, "the origin is outside the state bound"
        jac = self._jacobian_functions()
        u = np.zeros(self.n_inputs)
        r = self._f(x0, u)
        for _ in range(50):
            if np.linalg.norm(r, np.inf) <= tol:
                break
            B = np.asarray(jac(x0, u)[1], dtype=float)
            u_new = u + np.linalg.lstsq(B, -r, rcond=None)[0]
            r_new = self._f(x0, u_new)
            if not np.isfinite(r_new).all() or np.linalg.norm(r_new) >= np.linalg.norm(r):
                break
            u, r = u_new, r_new
        res = np.linalg.norm(r, np.inf)
        if res > tol:
            return None, (f"f(0, u) = 0 has no solution in u (least-squares residual "
                          f"max|f| = {res:.3g})")
        ulo, uhi = self.input_bounds
        if not ((ulo <= u) & (u <= uhi)).all():
            return None, f"the input that holds the origin, u_e = {u.tolist()}, is outside the input bound"
        return u, ""

    def linearize(self, x_e, u_e, dt=None, return_continuous=False):
        """Jacobians of ``f`` at ``(x_e, u_e)``, discretised by zero-order hold.

        Parameters
        ----------
        x_e : array_like, shape (n,)
        u_e : array_like, shape (J,)
            The point of linearisation; it need not be an equilibrium (then the
            pair describes the deviation dynamics only to first order, without
            the drift ``f(x_e, u_e)``).
        dt : float, optional
            Sample time; the plant's `dt` by default.
        return_continuous : bool, default False
            Also return the continuous pair.

        Returns
        -------
        A : numpy.ndarray, shape (n, n)
        B : numpy.ndarray, shape (n, J)
            ``x[t+1] - x_e ~ A (x[t] - x_e) + B (u[t] - u_e)``, with
            ``[[A, B], [0, I]] = expm([[A_c, B_c], [0, 0]] dt)``.
        A_c, B_c : numpy.ndarray
            Only if `return_continuous`: ``df/dx`` and ``df/du``.

        Raises
        ------
        ValueError
            If a point has the wrong shape, `dt` is not positive, or the
            Jacobians are not finite there.

        Examples
        --------
        >>> import systems
        >>> A, B = systems.vanderpol().linearize([0, 0], [0])
        >>> A.shape, B.shape
        ((2, 2), (2, 1))
        """
        from scipy.linalg import expm

        x_e, u_e = self._check_point(x_e, u_e)
        if dt is None:
            dt = self.dt
        if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        A_c, B_c = (np.asarray(m, dtype=float).reshape(self.n_states, -1)
                    for m in self._jacobian_functions()(x_e, u_e))
        if not (np.isfinite(A_c).all() and np.isfinite(B_c).all()):
            raise ValueError(f"the Jacobians of {self.name!r} at x_e = {x_e.tolist()}, u_e = "
                             f"{u_e.tolist()} are not finite (f is not differentiable there, "
                             f"e.g. a square root at 0): choose another operating point")
        n, J = self.n_states, self.n_inputs
        M = np.zeros((n + J, n + J))
        M[:n, :n], M[:n, n:] = A_c, B_c
        E = expm(M * float(dt))
        A, B = E[:n, :n], E[:n, n:]
        if return_continuous:
            return A, B, A_c, B_c
        return A, B

    def output_jacobian(self, x_e):
        """``C = dh/dx`` at `x_e`, shape ``(D, n)`` (the identity for identity outputs)."""
        x_e, _ = self._check_point(x_e, None)
        if self.output is self.states:
            return np.eye(self.n_states)
        fun = getattr(self, "_output_jac_fun", None)
        if fun is None:
            fun = self._output_jac_fun = ca.Function(
                "jac_h", [self.states], [ca.jacobian(self.output, self.states)])
        return np.asarray(fun(x_e), dtype=float).reshape(self.n_outputs, self.n_states)
