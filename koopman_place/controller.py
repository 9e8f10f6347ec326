"""The controller every design method returns: control law, closed-loop checks, linear views, persistence."""

import dataclasses
import numbers
import os

import numpy as np
import torch

from . import export, persistence
from ._validation import as_positive_int, as_seed
from .acker import acker_np
from .diagnostics import degenerate_runs
from .dmd import MATCHINGS, eigenvalue_error, hankel_dmd_eigvals
from .engine import closed_loop_runs, evaluate_policies
from .identification import DATA_INTEGRATORS
from .options import DesignOptions
from .place import place
from .policies import policy_from_state

__all__ = ["PolePlacementController", "load_controller", "model_from_policy", "controller_state"]


class PolePlacementController:
    """A designed pole-placement controller for a nonlinear plant, for any method.

    Do not build it directly: use :func:`design_pole_placement` or
    :func:`load_controller`.

    Attributes
    ----------
    plant : systems.ControlSystem
    method : str
    poles : numpy.ndarray of complex
        The target set (conjugate-closed).
    policy : koopman_place.policies.PolicyBatch
        The policy (one member), ``u = mean(y)``.
    history : dict
        Training history (empty for SL and SN apart from the SN fit's losses).
    info : dict
        Training summary: seed, wall time, stop epoch and reason, skipped steps.

    Examples
    --------
    >>> import numpy as np, systems
    >>> ctrl = design_pole_placement(systems.duffing(), [0.9, 0.85], method="sl", n_sequences=5)
    >>> ctrl(np.zeros(2)).shape, ctrl.F.shape
    ((1,), (1, 2))
    >>> Y, U, X = ctrl.simulate(3, T=50)
    >>> Y.shape, U.shape, X.shape
    ((3, 50, 2), (3, 49, 1), (3, 50, 2))
    """

    def __init__(self, plant, method, poles, policy, *, model=None, decoder=None, history=None,
                 info=None, options=None):
        self.plant = plant
        self.method = method
        self.poles = np.asarray(poles, dtype=complex)
        self.policy = policy
        self._model = model            # dict with A, B (and F, design_poles for SL)
        self._decoder = decoder        # list of (W, b) numpy, P = 1
        self.history = history or {}
        self.info = info or {}
        self.options = options or DesignOptions()

    # ---------------------------------------------------------- the model
    def _require_model(self, what):
        if self._model is None:
            raise AttributeError(
                f"the {self.method!r} controller is a model-free MLP policy: it has no latent "
                f"model, so {what} is not defined (use the 'koopman', 'sn' or 'sl' method)")
        return self._model

    @property
    def A(self):
        """Latent (or, for SL, measurement-space) state matrix, numpy ``(K, K)``."""
        return self._require_model("A")["A"].copy()

    @property
    def B(self):
        """Input matrix, numpy ``(K, J)``."""
        return self._require_model("B")["B"].copy()

    @property
    def F(self):
        """State-feedback gain for ``u = -F g``, numpy ``(J, K)`` (always 2-D)."""
        return self._require_model("F")["F"].copy()

    @property
    def design_poles(self):
        """Poles placed on the model: the targets, plus SL's extra poles when D > K."""
        return self._require_model("design_poles")["design_poles"].copy()

    @property
    def K(self):
        """Number of target poles."""
        return len(self.poles)

    # ------------------------------------------------------------- control
    def __call__(self, y, clip=True):
        """Control for measurements `y` of shape ``(..., D)`` -> ``(..., J)``.

        Parameters
        ----------
        y : array_like
        clip : bool, default True
            Clip to the plant's input bound, as the plant applies it.
        """
        y = np.asarray(y, dtype=np.float64)
        D = self.plant.n_outputs
        if y.shape[-1:] != (D,):
            raise ValueError(f"y must have shape (..., {D}), got {y.shape}")
        if not np.isfinite(y).all():
            raise ValueError("y contains non-finite values")
        lead = y.shape[:-1]
        with torch.no_grad():
            u = self.policy.mean(torch.from_numpy(y.reshape(1, -1, D))).numpy()
        u = u.reshape(lead + (self.plant.n_inputs,))
        return self.plant.clip_input(u) if clip else u

    def _x0(self, x0, n_runs, rng):
        if n_runs is not None:
            n_runs = as_positive_int(n_runs, "n_runs")
        if x0 is None:
            return self.plant.sample_initial_states(1 if n_runs is None else n_runs, rng)
        if isinstance(x0, bool):
            raise TypeError("x0 must be an array of initial states or a number of runs, got bool")
        if isinstance(x0, numbers.Integral):
            return self.plant.sample_initial_states(as_positive_int(x0, "x0 (a number of runs)"),
                                                    rng)
        x0 = self.plant._check_states(x0)
        if n_runs is not None and n_runs != x0.shape[0]:
            raise ValueError(f"n_runs = {n_runs} disagrees with the {x0.shape[0]} initial "
                             f"states of x0; give one of them")
        return x0

    def _check_T(self, T, dmd=True):
        if T is None:
            return self.options.T
        T = as_positive_int(T, "T")
        if T < 2:
            raise ValueError(f"T must be at least 2 samples, got {T}")
        if dmd and T < self.options.delay + self.K:
            raise ValueError(f"T must be at least delay + K = {self.options.delay} + {self.K} "
                             f"for the rank-{self.K} Hankel DMD estimate, got {T}")
        return T

    @staticmethod
    def _check_integrator(integrator):
        if not isinstance(integrator, str) or integrator not in DATA_INTEGRATORS:
            raise ValueError(f"integrator must be one of {DATA_INTEGRATORS}, got {integrator!r}")
        return integrator

    @staticmethod
    def _rng(seed):
        if isinstance(seed, np.random.Generator):
            return seed
        return np.random.default_rng(as_seed(seed))

    def simulate(self, x0=None, T=None, seed=0, n_runs=None, integrator="fast", noise=True):
        """Closed-loop runs with the deterministic policy.

        Parameters
        ----------
        x0 : array_like of shape (N, n), or int, optional
            Initial states, or a number of runs from the plant's initial-state box.
        T : int, optional
            Samples per run (the design's T by default, 200).
        seed : int or numpy.random.Generator, default 0
            Initial states (if drawn) and measurement noise.
        n_runs : int, optional
            Number of runs when `x0` is not given.
        integrator : {"fast", "cvodes"}
            The compiled RK4 path, or the CVODES reference.
        noise : bool, default True

        Returns
        -------
        Y : numpy.ndarray, shape (N, T, D)
        U : numpy.ndarray, shape (N, T-1, J)
            Applied (clipped) controls.
        X : numpy.ndarray, shape (N, T, n)
        """
        T = self._check_T(T, dmd=False)
        integrator = self._check_integrator(integrator)
        if not isinstance(noise, (bool, np.bool_)):
            raise TypeError(f"noise must be a bool, got {type(noise).__name__}")
        rng = self._rng(seed)
        x0 = self._x0(x0, n_runs, rng)
        if integrator == "cvodes":
            return self.plant.rollout(self, x0, T=T, seed=rng, noise=noise)
        ey = self.plant.measurement_noise(rng, x0.shape[0], T) if noise else None
        Y, U, X = closed_loop_runs(self.plant, self.policy, x0, T, ey=ey)
        return Y, self.plant.clip_input(U), X

    def evaluate(self, n_runs=50, seed=123, per_run=False, T=None, integrator="fast",
                 matching=None):
        """Eigenvalue error of deterministic closed-loop runs (the paper's MAE).

        Each run's eigenvalues are estimated by Hankel DMD (delay of the
        design, rank = number of target poles) and compared with the targets
        by :func:`koopman_place.eigenvalue_error`.

        Parameters
        ----------
        n_runs : int, default 50
        seed : int, default 123
            Initial states and measurement noise; the same seed gives the
            same runs for every controller of the plant (paired comparisons).
        per_run : bool, default False
            Return the ``(n_runs,)`` errors instead of their mean.
        T : int, optional
        integrator : {"fast", "cvodes"}
        matching : {"nearest", "one-to-one"}, optional
            Pole matching of the error; by default that of the design
            (``options.matching``, the paper's "nearest" unless changed).

        Returns
        -------
        float or numpy.ndarray

        Raises
        ------
        TypeError, ValueError
            For ``n_runs < 1``, a `seed` that is not an int in
            ``[0, 2**63 - 1]``, ``T <= delay``, an unknown `integrator` or
            `matching`.
        systems.core.SimulationError
            If a closed-loop run goes non-finite.
        """
        T = self._check_T(T)
        n_runs = as_positive_int(n_runs, "n_runs")
        seed = as_seed(seed)
        integrator = self._check_integrator(integrator)
        matching = self.options.matching if matching is None else matching
        if matching not in MATCHINGS:
            raise ValueError(f"matching must be one of {MATCHINGS}, got {matching!r}")
        if integrator == "fast":
            err = evaluate_policies(self.plant, self.policy, self.poles, n_runs=n_runs, seed=seed,
                                    T=T, delay=self.options.delay, matching=matching)[0]
        else:
            # Same draws as the fast path: initial states, then measurement noise.
            rng = np.random.default_rng(seed)
            x0 = self.plant.sample_initial_states(n_runs, rng)
            Y, _, _ = self.plant.rollout(self, x0, T=T, seed=rng)
            lam = hankel_dmd_eigvals(Y, delay=self.options.delay, rank=self.K, kernel="torch")
            err = eigenvalue_error(self.poles, lam, matching=matching)
        return err if per_run else float(np.mean(err))

    def evaluation_report(self, n_runs=50, seed=123, T=None):
        """Both metrics and the degenerate runs of one set of deterministic closed-loop runs.

        The runs are those of :meth:`evaluate` with the same `seed`.

        Returns
        -------
        dict
            ``errors``: ``{"nearest": (n_runs,), "one-to-one": (n_runs,)}``;
            ``constant``, ``saturated``: ``(n_runs,)`` bool, from
            :func:`koopman_place.diagnostics.degenerate_runs` (a constant run
            scores 0 against a target at 1 under "nearest" matching).
        """
        T = self._check_T(T)
        n_runs = as_positive_int(n_runs, "n_runs")
        Y, U, X = self.simulate(n_runs, T=T, seed=as_seed(seed))
        lam = hankel_dmd_eigvals(Y, delay=self.options.delay, rank=self.K, kernel="torch")
        errors = {m: np.asarray(eigenvalue_error(self.poles, lam, matching=m), dtype=float)
                  for m in MATCHINGS}
        deg = degenerate_runs(self.plant, Y, U, X)
        return {"errors": errors, "constant": deg.constant, "saturated": deg.saturated}

    def eigvals(self, n_runs=50, seed=123, T=None):
        """Hankel DMD eigenvalues of deterministic closed-loop runs, ``(n_runs, K)``."""
        Y, _, _ = self.simulate(as_positive_int(n_runs, "n_runs"), T=self._check_T(T), seed=seed)
        return hankel_dmd_eigvals(Y, delay=self.options.delay, rank=self.K, kernel="torch")

    # ------------------------------------------------------------ deploy
    def to_casadi(self, name="controller"):
        """The control law as a ``casadi.Function`` ``y (D,) -> u (J,)``, clipping included.

        Equal to ``ctrl(y)`` to rounding; see :func:`koopman_place.export.to_casadi`.
        """
        return export.to_casadi(self, name)

    def export_c(self, directory, name="controller"):
        """Write ``<name>.c`` and ``<name>.h`` (libm only) with ``int <name>_control(const double *y, double *u)``.

        See :func:`koopman_place.export.export_c`. Returns the two paths.
        """
        return export.export_c(self, directory, name)

    def export_onnx(self, path):
        """Write the control law as a float64 ONNX model (the ``export`` extra); see :func:`koopman_place.export.export_onnx`."""
        return export.export_onnx(self, path)

    # -------------------------------------------------------- persistence
    def save(self, path):
        """Save to an ``.npz`` file; :func:`load_controller` restores it exactly.

        The file is self-contained (see :mod:`koopman_place.persistence`) and
        written atomically.
        """
        persistence.save_controller_state(path, controller_state(self))

    def __repr__(self):
        lam = ", ".join(f"{p.real:.4g}{p.imag:+.4g}j" for p in self.poles)
        extra = ""
        if self.info.get("stop_epoch") is not None:
            extra = f", epochs={self.info['stop_epoch']} ({self.info.get('stop_reason')})"
        return (f"PolePlacementController(method={self.method!r}, plant={self.plant.name!r}, "
                f"poles=[{lam}]{extra})")

    # --------------------------------------------------- state-space views
    def to_statespace(self, output="latent", at=None):
        """The identified linear model as a discrete-time ``control.StateSpace``.

        Parameters
        ----------
        output : {"latent", "measurement"}, default "latent"
            ``"latent"``: ``(A, B, I, 0, dt)``, the outputs are the latent
            state ``g`` (koopman, sn) or the measurement ``y`` (sl, whose
            model is in measurement coordinates). ``"measurement"`` (koopman,
            sn): ``C`` is the Jacobian of the SN decoder at ``g0 = psi(y0)``,
            its linearisation around the operating point ``y0``.
        at : array_like of shape (D,), optional
            The operating point ``y0`` for ``output="measurement"``; default
            the noise-free measurement at the centre of the plant's
            initial-state box.

        Examples
        --------
        >>> import numpy as np, systems
        >>> ctrl = design_pole_placement(systems.vanderpol(), [0.9, 0.8], method="sl",
        ...                              n_sequences=5)
        >>> np.allclose(np.sort(ctrl.to_statespace().poles()), np.sort(np.linalg.eigvals(ctrl.A)))
        True
        """
        import control
        m = self._require_model("to_statespace()")
        n, J = m["A"].shape[0], m["B"].shape[1]
        if output not in ("latent", "measurement"):
            raise ValueError(f"output must be 'latent' or 'measurement', got {output!r}")
        if output == "latent" or self._decoder is None:
            C = np.eye(n)
        else:
            if at is None:
                lo, hi = self.plant.initial_state
                at = np.asarray(self.plant.output_function()(0.5 * (lo + hi))).ravel()
            at = np.asarray(at, dtype=np.float64).reshape(-1)
            if at.shape != (self.plant.n_outputs,) or not np.isfinite(at).all():
                raise ValueError(f"at must be a finite measurement of shape "
                                 f"({self.plant.n_outputs},), got {np.shape(at)}")
            with torch.no_grad():
                g0 = self.policy.psi(torch.from_numpy(at).reshape(1, 1, -1)).numpy().ravel()
            C = _relu_mlp_jacobian(self._decoder, g0)
        return control.ss(m["A"], m["B"], C, np.zeros((C.shape[0], J)), self.plant.dt)

    def closed_loop(self):
        """The designed latent closed loop ``(A - B F, B, I, 0, dt)`` as ``control.StateSpace``."""
        import control
        m = self._require_model("closed_loop()")
        n = m["A"].shape[0]
        return control.ss(m["A"] - m["B"] @ m["F"], m["B"], np.eye(n),
                          np.zeros((n, m["B"].shape[1])), self.plant.dt)


def model_from_policy(policy, j):
    """The latent model ``{A, B, F, design_poles}`` of member `j` of a Koopman policy batch.

    ``F`` is the gain the policy itself computes: Ackermann's for one
    input, :func:`koopman_place.place` with the member's learnt ``G`` for
    several.
    """
    A = policy.params["A"][j].detach().numpy().copy()
    B = policy.params["B"][j].detach().numpy().copy()
    if B.shape[1] == 1:
        F = acker_np(A, B, policy.poles[j], max_cond=np.inf)
    else:
        G = policy.params["G"][j].detach()
        with torch.no_grad():
            F, _ = place(torch.from_numpy(A), torch.from_numpy(B), policy.poles[j], G=G,
                         max_cond=np.inf, safe=True)
        F = F.numpy().copy()
    return {"A": A, "B": B, "F": F, "design_poles": policy.poles[j].copy()}


def _relu_mlp_jacobian(layers, g):
    """Jacobian d out / d g of a ReLU MLP ``[(W, b), ...]`` (ReLU between layers) at `g`."""
    h, jac = np.asarray(g, dtype=float), np.eye(len(g))
    for i, (W, b) in enumerate(layers):
        pre, jac = W @ h + b, W @ jac
        if i < len(layers) - 1:
            jac, h = (pre > 0)[:, None] * jac, np.maximum(pre, 0.0)
    return jac


def controller_state(ctrl):
    """Everything :func:`load_controller` needs, as plain data (see :mod:`koopman_place.persistence`)."""
    return {"method": ctrl.method, "poles": ctrl.poles, "policy": ctrl.policy.state_dict(),
            "model": ctrl._model, "decoder": ctrl._decoder, "history": ctrl.history,
            "info": ctrl.info, "options": ctrl.options.to_json(), "plant": ctrl.plant}


def load_controller(path, plant=None):
    """Load a controller saved with :meth:`PolePlacementController.save`.

    Parameters
    ----------
    path : str or path-like
    plant : systems.ControlSystem, optional
        The plant to attach; by default the one stored in the file is
        rebuilt (paper plants from their name, variant and parameters,
        user-defined plants from their serialised equations).

    Raises
    ------
    TypeError
        If `path` is not a path or `plant` is not a ``systems.ControlSystem``.
    ValueError
        If the file is missing, empty, truncated, damaged or not a
        controller file (the message names the file), if its format version
        is unknown, or if `plant` has other dimensions than the stored one.
    """
    state = persistence.load_controller_state(path, plant=plant)
    try:
        opts = dict(state["options"])
        if opts.get("extra_poles") is not None:
            opts["extra_poles"] = [complex(a, b) for a, b in opts["extra_poles"]]
        for key in ("rl_hidden", "loss_weights", "init_bandwidths", "init_gain_scales"):
            if key in opts:
                opts[key] = tuple(opts[key])
        # Options added after a file was written take their defaults.
        known = {f.name for f in dataclasses.fields(DesignOptions)}
        opts = {k: v for k, v in opts.items() if k in known}
        if isinstance(opts.get("operating_point"), list):
            opts["operating_point"] = tuple(np.asarray(v) for v in opts["operating_point"])
        return PolePlacementController(state["plant"], state["method"], state["poles"],
                                       policy_from_state(state["policy"]), model=state["model"],
                                       decoder=state["decoder"], history=state["history"],
                                       info=state["info"], options=DesignOptions(**opts))
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as exc:
        raise ValueError(f"{os.fspath(path)!r} is a damaged controller file: cannot rebuild the "
                         f"controller from it ({type(exc).__name__}: {exc})") from None
