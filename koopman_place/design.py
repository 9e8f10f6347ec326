"""Pole-placement design for nonlinear plants: ``design_pole_placement(system, poles)``.

Four methods, one controller type:

- ``"koopman"`` (default): the paper's end-to-end learner,
  ``u = -acker(A, B, poles) psi(y)``, pretrained with SN, then trained by
  REINFORCE through the Ackermann layer.
- ``"sl"``: least-squares linear model ``y[t+1] = A y[t] + B u[t]``, then
  Ackermann, fixed: ``u = -F y``.
- ``"sn"``: Koopman autoencoder identification, then Ackermann, fixed:
  ``u = -F psi(y)``.
- ``"rl"``: model-free REINFORCE with a plain MLP policy.

The Ackermann-based methods (koopman, sl, sn) are single-input; rl accepts
any number of inputs.
"""

import dataclasses
import json
import numbers
import time

import numpy as np
import torch

from ._validation import check_poles
from .acker import acker_np
from .dmd import eigenvalue_error, hankel_dmd_eigvals
from .engine import TrainConfig, closed_loop_runs, evaluate_policies, train_policy_gradient
from .identification import AutoencoderConfig, fit_koopman_autoencoder
from .policies import KoopmanPolicy, policy_from_state

__all__ = ["design_pole_placement", "design_many", "PolePlacementController", "DesignOptions",
           "load_controller", "METHODS", "identify_sn"]

METHODS = ("koopman", "sl", "sn", "rl")
_ACKERMANN_METHODS = ("koopman", "sl", "sn")


@dataclasses.dataclass
class DesignOptions:
    """Options of :func:`design_pole_placement`; the defaults are the paper's protocol.

    Attributes
    ----------
    max_epochs : int
        Policy-gradient epochs at most (koopman, rl). Paper: 10,000.
    batch_size : int
        Closed-loop runs per epoch. Paper: 10.
    lr : float
        Adam learning rate of the policy gradient. Paper: 1e-3.
    gamma : float
        Discount factor. Paper: 0.99.
    sigma : float or None
        Exploration std; None gives the paper's ``sigma^2`` = half the control
        bound width.
    T : int
        Samples per run, in training and evaluation. Paper: 200.
    delay : int
        Hankel DMD delay. Paper: 5.
    n_validation : int
        Fixed validation runs for early stopping (our choice: 20).
    eval_every : int
        Epochs between validations (our choice: 20).
    patience : int
        Epochs without validation improvement before stopping (our choice: 2,000).
    max_cond : float
        Ackermann steps with a worse-conditioned controllability matrix are skipped.
    n_sequences : int
        Random-control sequences of the SL / SN identification data. Paper: 100.
    pretrain_epochs : int
        Maximum epochs of the SN autoencoder fit (our choice: 200).
    pretrain_patience : int
        Early-stopping patience of the SN fit, in epochs (our choice: 20).
    sn_batch_size : int
        Windows per Adam step of the SN fit (our choice: 128).
    hidden : int
        Hidden width of psi, decoder and the RL policy. Paper: 8.
    rl_hidden : tuple of int
        Hidden widths of the RL policy. Paper: (8, 2).
    horizon : int
        SN prediction horizon L. Paper: 4.
    loss_weights : tuple of float
        SN weights of (reconstruction, latent prediction, measurement prediction)
        errors (our choice: (1, 1, 1)).
    extra_poles : sequence of complex or None
        SL only: poles added to the target set when the measurement has more
        dimensions than there are targets. None: a real pole at 0.5 max|lambda|
        for each missing one (SPEC.md decision 6).
    progress : bool
        Show progress bars.
    callback : callable or None
        Per-epoch hook of the policy-gradient engine (see
        :func:`koopman_place.engine.train_policy_gradient`).
    """

    max_epochs: int = 10_000
    batch_size: int = 10
    lr: float = 1e-3
    gamma: float = 0.99
    sigma: object = None
    T: int = 200
    delay: int = 5
    n_validation: int = 20
    eval_every: int = 20
    patience: int = 2_000
    max_cond: float = 1e8
    n_sequences: int = 100
    pretrain_epochs: int = 200
    pretrain_patience: int = 20
    sn_batch_size: int = 128
    hidden: int = 8
    rl_hidden: tuple = (8, 2)
    horizon: int = 4
    loss_weights: tuple = (1.0, 1.0, 1.0)
    extra_poles: object = None
    progress: bool = False
    callback: object = None

    @classmethod
    def from_kwargs(cls, **kwargs):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise TypeError(f"design_pole_placement() got unexpected keyword argument(s) "
                            f"{unknown}; valid options are {sorted(names)}")
        return cls(**kwargs)

    def train_config(self):
        return TrainConfig(max_epochs=self.max_epochs, batch_size=self.batch_size, lr=self.lr,
                           gamma=self.gamma, sigma=self.sigma, T=self.T, delay=self.delay,
                           eval_every=self.eval_every, patience=self.patience,
                           n_validation=self.n_validation, max_cond=self.max_cond,
                           progress=self.progress)

    def autoencoder_config(self, K):
        return AutoencoderConfig(K=K, hidden=self.hidden, horizon=self.horizon,
                                 weights=tuple(self.loss_weights), max_epochs=self.pretrain_epochs,
                                 patience=self.pretrain_patience, batch_size=self.sn_batch_size)

    def to_json(self):
        d = dataclasses.asdict(self)
        d["callback"] = None
        if d["extra_poles"] is not None:
            d["extra_poles"] = [[complex(p).real, complex(p).imag] for p in d["extra_poles"]]
        return d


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
        if x0 is None:
            if n_runs is None:
                n_runs = 1
            return self.plant.sample_initial_states(n_runs, rng)
        if isinstance(x0, numbers.Integral) and not isinstance(x0, bool):
            return self.plant.sample_initial_states(int(x0), rng)
        return self.plant._check_states(x0)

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
        T = self.options.T if T is None else T
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        x0 = self._x0(x0, n_runs, rng)
        if integrator == "cvodes":
            return self.plant.rollout(self, x0, T=T, seed=rng, noise=noise)
        if integrator != "fast":
            raise ValueError(f"integrator must be 'fast' or 'cvodes', got {integrator!r}")
        ey = self.plant.measurement_noise(rng, x0.shape[0], T) if noise else None
        Y, U, X = closed_loop_runs(self.plant, self.policy, x0, T, ey=ey)
        return Y, self.plant.clip_input(U), X

    def evaluate(self, n_runs=50, seed=123, per_run=False, T=None, integrator="fast"):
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

        Returns
        -------
        float or numpy.ndarray
        """
        T = self.options.T if T is None else T
        if integrator == "fast":
            err = evaluate_policies(self.plant, self.policy, self.poles, n_runs=n_runs, seed=seed,
                                    T=T, delay=self.options.delay)[0]
        else:
            # Same draws as the fast path: initial states, then measurement noise.
            rng = np.random.default_rng(seed)
            x0 = self.plant.sample_initial_states(n_runs, rng)
            Y, _, _ = self.plant.rollout(self, x0, T=T, seed=rng)
            lam = hankel_dmd_eigvals(Y, delay=self.options.delay, rank=self.K)
            err = eigenvalue_error(self.poles, lam)
        return err if per_run else float(np.mean(err))

    def eigvals(self, n_runs=50, seed=123, T=None):
        """Hankel DMD eigenvalues of deterministic closed-loop runs, ``(n_runs, K)``."""
        Y, _, _ = self.simulate(n_runs, T=T, seed=seed)
        return hankel_dmd_eigvals(Y, delay=self.options.delay, rank=self.K)

    # -------------------------------------------------------- persistence
    def save(self, path):
        """Save to an ``.npz`` file; :func:`load_controller` restores it exactly."""
        arrays = {}
        state = self.policy.state_dict()
        for k, v in state["params"].items():
            arrays[f"policy/{k}"] = v
        meta = {"method": self.method, "poles": [[p.real, p.imag] for p in self.poles],
                "policy": {k: v for k, v in state.items() if k not in ("params", "poles")},
                "plant": _plant_spec(self.plant), "options": self.options.to_json(),
                "info": _jsonable(self.info), "format": 1}
        if "poles" in state:
            arrays["policy_poles"] = np.asarray(state["poles"])
        if self._model is not None:
            for k, v in self._model.items():
                arrays[f"model/{k}"] = np.asarray(v)
        if self._decoder is not None:
            for i, (W, b) in enumerate(self._decoder):
                arrays[f"decoder/{i}/W"] = W
                arrays[f"decoder/{i}/b"] = b
        for k, v in self.history.items():
            arrays[f"history/{k}"] = np.asarray(v)
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)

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


# ---------------------------------------------------------------- helpers

def _relu_mlp_jacobian(layers, g):
    """Jacobian d out / d g of a ReLU MLP ``[(W, b), ...]`` (ReLU between layers) at `g`."""
    h, jac = np.asarray(g, dtype=float), np.eye(len(g))
    for i, (W, b) in enumerate(layers):
        pre, jac = W @ h + b, W @ jac
        if i < len(layers) - 1:
            jac, h = (pre > 0)[:, None] * jac, np.maximum(pre, 0.0)
    return jac


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def _plant_spec(plant):
    spec = {"name": plant.name}
    if hasattr(plant, "variant") and hasattr(plant, "parameters"):
        spec.update(variant=plant.variant, parameters=plant.parameters, dt=plant.dt,
                    noise_std=plant.noise_std)
    return spec


def _check_plant(system):
    from systems import ControlSystem
    if not isinstance(system, ControlSystem):
        raise TypeError(f"system must be a systems.ControlSystem, got {type(system).__name__}")
    return system


def _check_method(method, system):
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method in _ACKERMANN_METHODS and system.n_inputs != 1:
        raise ValueError(f"method {method!r} uses Ackermann's formula, which is single-input, but "
                         f"system {system.name!r} has {system.n_inputs} inputs; only method 'rl' "
                         f"supports several inputs")
    if not system.has_input_bounds:
        raise ValueError(f"system {system.name!r} has no finite input bounds; every method needs "
                         f"them (random-control identification data, exploration noise sigma^2 = "
                         f"half the bound width, clipping)")


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    return int(seed)


def _sl_design_poles(poles, D, extra_poles):
    K = len(poles)
    if extra_poles is None:
        if K > D:
            raise ValueError(f"method 'sl' places poles on a {D}-dimensional measurement-space "
                             f"model, so it takes at most {D} poles, got {K}")
        extra = np.full(D - K, 0.5 * np.max(np.abs(poles)), dtype=complex)
    else:
        extra = check_poles(extra_poles, name="extra_poles")
    full = np.concatenate([poles, extra])
    if len(full) != D:
        raise ValueError(f"method 'sl' needs {D} poles for its {D}-dimensional model: got "
                         f"{K} target poles and {len(extra)} extra_poles")
    return check_poles(full, n=D, name="poles + extra_poles")


def identification_data(plant, seeds, n_sequences, T):
    """Random-control data of each seed, stacked: ``(P, N, T, D)``, ``(P, N, T-1, J)``."""
    data = [plant.random_control_data(n_sequences, T, seed=s) for s in seeds]
    return np.stack([d[0] for d in data]), np.stack([d[1] for d in data])


def identify_sn(plant, seeds, K, options=None):
    """SN identification of `plant` for each seed, batched: an :class:`AutoencoderFit`.

    The data of seed ``s`` is ``plant.random_control_data(n_sequences, T, seed=s)``.
    """
    options = DesignOptions() if options is None else options
    Y, U = identification_data(plant, seeds, options.n_sequences, options.T)
    return fit_koopman_autoencoder(Y, U, seeds, options.autoencoder_config(K))


def _policy_from_fits(jobs, fit_of_seed, options):
    """A KoopmanPolicy with one member per job, from the SN fit of the job's seed."""
    fits = [fit_of_seed[seed] for _, seed in jobs]
    psi = [(torch.cat([f.psi_layers[i][0] for f in fits]), torch.cat([f.psi_layers[i][1] for f in fits]))
           for i in range(len(fits[0].psi_layers))]
    return KoopmanPolicy(psi, torch.cat([f.A for f in fits]), torch.cat([f.B for f in fits]),
                         np.stack([target for target, _ in jobs]), max_cond=options.max_cond)


def _model_of(policy, j):
    A = policy.params["A"][j].detach().numpy().copy()
    B = policy.params["B"][j].detach().numpy().copy()
    F = acker_np(A, B, policy.poles[j], max_cond=np.inf)
    return {"A": A, "B": B, "F": F, "design_poles": policy.poles[j].copy()}


def design_many(system, jobs, method="koopman", *, sn_fits=None, **options):
    """Design one controller per ``(poles, seed)`` job, trained side by side as one batch.

    This is what :func:`design_pole_placement` calls with a single job; the
    experiment sweep calls it with all targets and seeds of a system, so
    that the policy-gradient engine trains them in one batched problem.

    Parameters
    ----------
    system : systems.ControlSystem
    jobs : sequence of (poles, seed)
    method : {"koopman", "sl", "sn", "rl"}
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
    _check_method(method, system)
    opts = options if isinstance(options, DesignOptions) else DesignOptions.from_kwargs(**options)
    jobs = [(check_poles(p, name="poles"), _check_seed(s)) for p, s in jobs]
    if not jobs:
        raise ValueError("jobs must not be empty")
    K = len(jobs[0][0])
    if any(len(p) != K for p, _ in jobs):
        raise ValueError("all jobs of one batch need the same number of poles")
    if opts.T <= opts.delay:
        raise ValueError(f"T ({opts.T}) must exceed delay ({opts.delay})")
    t0 = time.perf_counter()
    if method == "sl":
        from baselines.sl import design_sl
        return design_sl(system, jobs, opts)
    if method == "rl":
        from baselines.rl import design_rl
        return design_rl(system, jobs, opts)

    sn_fits = {} if sn_fits is None else sn_fits
    missing = sorted({s for _, s in jobs if s not in sn_fits})
    if missing:
        fit = identify_sn(system, missing, K, opts)
        for j, s in enumerate(missing):
            sn_fits[s] = fit.select([j])
    for _, s in jobs:
        if sn_fits[s].A.shape[-1] != K:
            raise ValueError(f"the SN fit given for seed {s} has K = {sn_fits[s].A.shape[-1]}, "
                             f"but {K} poles were asked for")
    t_sn = time.perf_counter() - t0
    policy = _policy_from_fits(jobs, sn_fits, opts)
    if method == "sn":
        from baselines.sn import wrap_sn
        return wrap_sn(system, jobs, policy, sn_fits, opts, t_sn)

    # The proposed method: SN-pretrained, then end-to-end REINFORCE.
    seeds = [s for _, s in jobs]
    results = train_policy_gradient(system, policy, policy.poles, seeds, opts.train_config(),
                                    callback=opts.callback)
    wall = time.perf_counter() - t0
    out = []
    for j, ((target, seed), res) in enumerate(zip(jobs, results)):
        single = policy.select(j)
        fit = sn_fits[seed]
        out.append(PolePlacementController(
            system, "koopman", target, single, model=_model_of(policy, j),
            decoder=[(W[0].numpy().copy(), b[0].numpy().copy()) for W, b in fit.decoder_layers],
            history=res.history,
            info={"seed": seed, "wall_time": wall / len(jobs), "batch_wall_time": wall,
                  "sn_wall_time": t_sn, "stop_epoch": res.stop_epoch,
                  "stop_reason": res.stop_reason, "best_epoch": res.best_epoch,
                  "n_skipped": res.n_skipped, "best_validation_error": res.best_validation_error,
                  "sn_best_epoch": int(fit.best_epoch[0])},
            options=opts))
    return out


def design_pole_placement(system, poles, method="koopman", seed=0, **options):
    """Design a controller that places the eigenvalues of a nonlinear closed loop.

    The closed loop's eigenvalues are those that Hankel DMD measures on
    controlled runs of the real (nonlinear) plant; the design aims to bring
    them to `poles`.

    Parameters
    ----------
    system : systems.ControlSystem
        Single-input for the Ackermann methods, with finite input bounds.
    poles : array_like of complex
        The whole target set, closed under complex conjugation (as MATLAB's
        ``place``); its length K sets the latent dimension of the Koopman
        methods and the DMD rank. For SL on a D-dimensional measurement,
        D - K extra poles are added (``extra_poles``).
    method : {"koopman", "sl", "sn", "rl"}, default "koopman"
        Which of the paper's methods; see the module docstring.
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
        For an unknown option, a non-integer seed, or a system that is not a
        ``systems.ControlSystem``.
    ValueError
        For an unknown method, poles that are not conjugate-closed or of the
        wrong count, a multi-input system with an Ackermann method, or a
        system without input bounds.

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


def load_controller(path, plant=None):
    """Load a controller saved with :meth:`PolePlacementController.save`.

    Parameters
    ----------
    path : str or path-like
    plant : systems.ControlSystem, optional
        Needed for user-defined systems; the paper's systems are rebuilt from
        their saved name, variant and parameters.
    """
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes().decode())
    if plant is None:
        import systems
        spec = meta["plant"]
        if "variant" not in spec or spec["name"] not in systems.SYSTEMS:
            raise ValueError(f"the controller was designed for the user-defined system "
                             f"{spec['name']!r}: pass plant= to load it")
        plant = systems.SYSTEMS[spec["name"]](spec["variant"], dt=spec["dt"],
                                              noise_std=spec["noise_std"], **spec["parameters"])
    state = dict(meta["policy"])
    state["params"] = {k[len("policy/"):]: v for k, v in arrays.items() if k.startswith("policy/")}
    if "policy_poles" in arrays:
        state["poles"] = arrays["policy_poles"]
    policy = policy_from_state(state)
    model = {k[len("model/"):]: v for k, v in arrays.items() if k.startswith("model/")} or None
    n_dec = len([k for k in arrays if k.startswith("decoder/") and k.endswith("/W")])
    decoder = [(arrays[f"decoder/{i}/W"], arrays[f"decoder/{i}/b"]) for i in range(n_dec)] or None
    history = {k[len("history/"):]: v for k, v in arrays.items() if k.startswith("history/")}
    opts = dict(meta["options"])
    if opts.get("extra_poles") is not None:
        opts["extra_poles"] = [complex(a, b) for a, b in opts["extra_poles"]]
    for key in ("rl_hidden", "loss_weights"):
        opts[key] = tuple(opts[key])
    poles = np.array([complex(a, b) for a, b in meta["poles"]])
    return PolePlacementController(plant, meta["method"], poles, policy, model=model,
                                   decoder=decoder, history=history, info=meta["info"],
                                   options=DesignOptions(**opts))
