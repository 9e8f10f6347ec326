"""Options of :func:`koopman_place.design_pole_placement`; the defaults are the paper's protocol."""

import dataclasses
import numbers

import numpy as np

from ._validation import check_factor
from .dmd import DMD_KERNELS
from .engine import SCORES, TrainConfig
from .identification import DATA_INTEGRATORS, SN_KERNELS, AutoencoderConfig
from .pathwise import CLAMP_GRADIENTS

__all__ = ["DesignOptions"]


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
        errors (our choice: (1, 1, 1)). Three finite numbers >= 0, at least
        one of them > 0 (a zero weight switches a term off).
    extra_poles : sequence of complex or None
        SL only: poles added to the target set when the measurement has more
        dimensions than there are targets. None: a real pole at 0.5 max|lambda|
        for each missing one (decision D6 of the README).
    matching : {"nearest", "one-to-one"}
        Pole matching of the eigenvalue error, in the reward, the validation
        and :meth:`PolePlacementController.evaluate`. "nearest" is the paper's.
    init : {"select", "sn", "local", "sl"}
        Start of the proposed method (decision D12 of the README): "select"
        (our default) runs the SN fit and the data-driven linear starts
        (global least squares and local models around an operating point
        estimated from the data) on the validation runs and keeps the best;
        "sn" is the paper's SN pretraining alone.
    init_bandwidths : tuple of float
        Kernel widths (in data standard deviations) of the local linear
        starts (our choice: (0.25, 0.5, 1.0)).
    init_gain_scales : tuple of float
        Factors applied to the gain of every data-driven linear start; each
        scaled gain is a further candidate of the validation selection
        (decision D15 of the README; our choice: the 19 factors ``1.05 ** k``,
        ``k = -4 ... 14``, from 0.82 to 1.98).
        ``(1.0,)`` keeps the designed gains only.
    init_selection_runs : int
        Runs on which the leading start candidates are finally ranked: the
        ``n_validation`` validation runs and further runs of the same seed
        (decision D17 of the README; our choice: 100). At most
        ``n_validation`` ranks on the validation runs alone.
    probe_epochs : int
        After training, the best start of another model family (SN fit, global
        or local linear model) is trained for this many epochs and kept, and
        trained on, if it beats the result (decision D16 of the README). 0
        (default) switches the probe off; 400 is the setting measured there.
    restarts : int
        When training makes no progress on its start, train again from the
        best-ranked start of a model not tried yet (a scaled gain, D15,
        counts as its model), this many times at most (our choice: 1), each
        time for at most ``min(max_epochs, patience)`` epochs.
    pathwise_lr : float
        Adam learning rate of the pathwise methods (our choice: 1e-3).
    pathwise_steps : int
        Gradient steps at most of the pathwise methods (our choice: 1,200;
        decision D26 of the README).
    pathwise_eval_every, pathwise_patience : int
        Validation interval and patience of the pathwise methods, in steps
        (our choice: 5 and 100).
    pathwise_backtrack : float or None
        ``method="pathwise"``: a validation error above this multiple of the
        best so far returns the policy to its best parameters, clears its
        Adam moments and multiplies its learning rate by `pathwise_lr_decay`
        (decision D18 of the README). None (default): never.
    pathwise_lr_decay : float
        Learning-rate factor of a backtrack and of a plateau decay, in (0, 1]
        (default 0.5).
    pathwise_plateau_decays : int
        ``method="pathwise"``: a start that reaches `pathwise_patience` steps
        without a validation improvement returns to its best parameters,
        clears its Adam moments, multiplies its learning rate by
        `pathwise_lr_decay` and goes on, at most this many times before a
        plateau stops it (our choice: 2; 0, the first plateau stops it, was
        the behaviour before decision D27 of the README).
    pathwise_lr_schedule : {"constant", "cosine"}
        ``method="pathwise"``: learning-rate schedule over `pathwise_steps`
        (default "constant"; D18).
    pathwise_clamp_gradient : {"exact", "straight-through", "straight-through-all"}
        ``method="pathwise"``: derivative of the plant's state clamp in the
        adjoint, that of the clamp (default) or the identity (a surrogate
        gradient; decision D22 of the README); "straight-through-all" also
        passes the gradient through the input clip. The forward runs are the same.
    pathwise_starts : int
        ``method="pathwise"``: starts trained per job, the chosen start and
        the best-ranked starts of further model families (D16), the lowest
        best validation error kept (our choice: 3; decisions D22 and D26 of
        the README).
    operating_point : None, str or (array_like, array_like)
        Linearisation design only: ``(x_e, u_e)``, a rule (``"auto"``,
        ``"origin"``, ``"natural"``), or None for decision D9 of the README.
    data_integrator : {"fast", "cvodes"}
        Integrator of the SL / SN identification data: the compiled RK4 path
        (our choice, decision D11) or the CVODES reference.
    score : {"compiled", "torch"}
        Where the REINFORCE gradient is computed (koopman, rl): accumulated
        by the compiled rollout (default) or by a second pass in torch; the
        same gradient to rounding (see :class:`koopman_place.engine.TrainConfig`).
    starts : int
        Starts trained side by side per job by the proposed REINFORCE method
        (``method="koopman"``): the chosen start and the best-ranked starts of
        further model families (D16), on the same runs; the lowest best
        validation error is kept (decision D23 of the README; our choice: 2;
        1 trains the chosen start alone).
    backtrack : float or None
        ``method="koopman"``: a REINFORCE start that has improved on its
        start and whose validation error then exceeds this factor times its
        best returns to its best parameters with fresh Adam moments and half
        its learning rate (decision D29 of the README; our choice: 10, an
        order of magnitude; None is the paper's training). The RL baseline
        keeps the paper's training.
    sn_restarts : int
        SN fits per seed for the proposed methods' start (decision D21 of the
        README): the first is the paper's single fit, the others start from
        other initialisations with the same held-out sequences, and the fit
        of least held-out loss is kept (our choice: 3; 1 is the paper's). The
        SN baseline always uses the single fit.
    check_runs : int
        ``method="koopman"``: fresh closed-loop runs (their own random
        stream, apart from training, validation and the evaluation seeds)
        on which the kept controller is checked after training (our choice:
        50; 0 skips the check); the error is ``info["check_error"]`` (decision
        D24 of the README).
    warn_ratio : float
        ``method="koopman"``: a design is flagged, with a warning, when its
        training improved the validation error of its start by less than
        this factor or made all its progress in the first five validations
        (``"little_progress"``), or when its check error exceeds its best
        validation error by more than this factor (``"check_mismatch"``);
        our choice: 2 (decision D24 of the README).
    dmd_kernel : {"compiled", "torch"}
        How the Hankel DMD of the training reward, the validation runs and
        the start selection is computed (decision D25 of the README): one C
        call for all runs (default), or the torch path of
        :func:`koopman_place.hankel_dmd_eigvals`; the same eigenvalues to
        rounding. Reported errors (:meth:`PolePlacementController.evaluate`)
        always use the torch path.
    sn_kernel : {"compiled", "numpy"}
        How the SN fit computes its minibatch Adam steps (decision D20 of the
        README): one generated C call per epoch (default), or the numpy/torch
        gradient; the same fit to rounding (see
        :class:`koopman_place.identification.AutoencoderConfig`).
    progress : bool or None
        Show a progress bar with an ETA during training; None (default):
        only when standard error is a terminal.
    callback : callable or None
        Per-epoch hook of the policy-gradient engine (see
        :func:`koopman_place.engine.train_policy_gradient`).

    Raises
    ------
    TypeError
        If a field has the wrong type: integer fields take an ``int`` (not a
        ``bool`` or a ``float``), real fields a real number (not a string).
    ValueError
        If a field is out of range (e.g. ``horizon=0``, ``batch_size < 2``,
        ``T <= delay``, ``gamma`` outside ``(0, 1]``). Every option is checked
        when the options are built, before any data is generated or fitted.

    Examples
    --------
    >>> DesignOptions(max_epochs=100).max_epochs
    100
    >>> DesignOptions(horizon=0)
    Traceback (most recent call last):
    ...
    ValueError: horizon must be positive, got 0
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
    matching: str = "nearest"
    init: str = "select"
    init_bandwidths: tuple = (0.25, 0.5, 1.0)
    init_gain_scales: tuple = tuple(float(g) for g in np.round(1.05 ** np.arange(-4, 15), 4))
    restarts: int = 1
    probe_epochs: int = 0
    init_selection_runs: int = 100
    pathwise_lr: float = 1e-3
    pathwise_steps: int = 1200
    pathwise_eval_every: int = 5
    pathwise_patience: int = 100
    pathwise_backtrack: object = None
    pathwise_lr_decay: float = 0.5
    pathwise_plateau_decays: int = 2
    pathwise_lr_schedule: str = "constant"
    pathwise_clamp_gradient: str = "exact"
    pathwise_starts: int = 3
    operating_point: object = None
    data_integrator: str = "fast"
    score: str = "compiled"
    sn_kernel: str = "compiled"
    dmd_kernel: str = "compiled"
    sn_restarts: int = 3
    starts: int = 2
    backtrack: object = 10.0
    check_runs: int = 50
    warn_ratio: float = 2.0
    progress: object = None
    callback: object = None

    def __post_init__(self):
        self.validate()

    def validate(self):
        """Check every field; see the class docstring for the rules. Returns self."""
        for name, minimum in (("max_epochs", 0), ("batch_size", 2), ("T", 2), ("delay", 1),
                              ("n_validation", 1), ("eval_every", 1), ("patience", 0),
                              ("n_sequences", 2), ("pretrain_epochs", 1),
                              ("pretrain_patience", 1), ("sn_batch_size", 1), ("hidden", 1),
                              ("horizon", 1), ("probe_epochs", 0), ("sn_restarts", 1), ("starts", 1),
                              ("init_selection_runs", 1), ("check_runs", 0)):
            setattr(self, name, _check_int(getattr(self, name), name, minimum))
        if self.T <= self.delay:
            raise ValueError(f"T ({self.T}) must exceed delay ({self.delay})")
        self.lr = _check_real(self.lr, "lr")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        self.gamma = _check_real(self.gamma, "gamma")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma}")
        if self.sigma is not None:
            if isinstance(self.sigma, (str, bytes, bool)):
                raise TypeError(f"sigma must be a positive number, an array of them or None, "
                                f"got {type(self.sigma).__name__}")
            try:
                sig = np.asarray(self.sigma, dtype=float)
            except (TypeError, ValueError):
                raise TypeError(f"sigma must be a positive number, an array of them or None, "
                                f"got {self.sigma!r}") from None
            if sig.size == 0 or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
                raise ValueError(f"sigma must be finite and > 0 (a zero exploration std gives "
                                 f"no policy gradient), got {self.sigma!r}")
        self.max_cond = _check_real(self.max_cond, "max_cond", allow_inf=True)
        if self.max_cond < 1:
            raise ValueError(f"max_cond must be >= 1 (a condition number), got {self.max_cond}")
        if isinstance(self.rl_hidden, (str, bytes)) or not isinstance(self.rl_hidden, (tuple, list)):
            raise TypeError(f"rl_hidden must be a tuple of positive ints, got {self.rl_hidden!r}")
        self.rl_hidden = tuple(_check_int(h, f"rl_hidden[{i}]", 1)
                               for i, h in enumerate(self.rl_hidden))
        if isinstance(self.loss_weights, (str, bytes)) or not isinstance(self.loss_weights,
                                                                         (tuple, list, np.ndarray)):
            raise TypeError(f"loss_weights must be a tuple of three numbers, got "
                            f"{self.loss_weights!r}")
        if len(self.loss_weights) != 3:
            raise ValueError(f"loss_weights must hold 3 weights (reconstruction, latent "
                             f"prediction, measurement prediction), got {len(self.loss_weights)}")
        w = tuple(_check_real(v, f"loss_weights[{i}]") for i, v in enumerate(self.loss_weights))
        if any(v < 0 for v in w) or not any(v > 0 for v in w):
            raise ValueError(f"loss_weights must be >= 0 with at least one > 0, got {w}")
        self.loss_weights = w
        if isinstance(self.init_gain_scales, (str, bytes)) or not isinstance(
                self.init_gain_scales, (tuple, list, np.ndarray)):
            raise TypeError(f"init_gain_scales must be a tuple of numbers > 0, got "
                            f"{self.init_gain_scales!r}")
        g = tuple(_check_real(v, f"init_gain_scales[{i}]") for i, v in enumerate(self.init_gain_scales))
        if not g or any(v <= 0 for v in g):
            raise ValueError(f"init_gain_scales must hold at least one number > 0, got {g}")
        self.init_gain_scales = g
        if self.extra_poles is not None and np.size(self.extra_poles) > 0:
            from ._validation import check_poles
            check_poles(self.extra_poles, name="extra_poles")
        op = self.operating_point
        if op is not None:
            if isinstance(op, str):
                if op not in ("auto", "origin", "natural"):
                    raise ValueError(f"operating_point must be 'auto', 'origin', 'natural', a "
                                     f"pair (x_e, u_e) or None, got {op!r}")
            else:
                try:
                    x_e, u_e = op
                except (TypeError, ValueError):
                    raise TypeError(f"operating_point must be None, a rule name or a pair "
                                    f"(x_e, u_e), got {op!r}") from None
                for part, v in (("x_e", x_e), ("u_e", u_e)):
                    try:
                        a = np.asarray(v, dtype=float)
                    except (TypeError, ValueError):
                        raise TypeError(f"operating_point {part} must be numeric, "
                                        f"got {v!r}") from None
                    if not np.all(np.isfinite(a)):
                        raise ValueError(f"operating_point {part} must be finite, got {v!r}")
        # Ratios to the best validation error, and learning-rate factors.
        if self.pathwise_backtrack is not None:
            self.pathwise_backtrack = check_factor(self.pathwise_backtrack, "pathwise_backtrack", 1)
        self.pathwise_lr_decay = check_factor(self.pathwise_lr_decay, "pathwise_lr_decay", 0, 1,
                                              low_open=True)
        if self.pathwise_lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"pathwise_lr_schedule must be 'constant' or 'cosine', "
                             f"got {self.pathwise_lr_schedule!r}")
        if self.backtrack is not None:
            self.backtrack = check_factor(self.backtrack, "backtrack", 1, low_open=True)
        self.warn_ratio = _check_real(self.warn_ratio, "warn_ratio")
        if self.warn_ratio <= 1:
            raise ValueError(f"warn_ratio must be above 1 (a factor between two errors), "
                             f"got {self.warn_ratio}")
        self.pathwise_starts = _check_int(self.pathwise_starts, "pathwise_starts", 1)
        self.pathwise_plateau_decays = _check_int(self.pathwise_plateau_decays,
                                                  "pathwise_plateau_decays", 0)
        if self.pathwise_clamp_gradient not in CLAMP_GRADIENTS:
            raise ValueError(f"pathwise_clamp_gradient must be one of {CLAMP_GRADIENTS}, "
                             f"got {self.pathwise_clamp_gradient!r}")
        if self.data_integrator not in DATA_INTEGRATORS:
            raise ValueError(f"data_integrator must be one of {DATA_INTEGRATORS}, "
                             f"got {self.data_integrator!r}")
        if self.score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {self.score!r}")
        if self.dmd_kernel not in DMD_KERNELS:
            raise ValueError(f"dmd_kernel must be one of {DMD_KERNELS}, got {self.dmd_kernel!r}")
        if self.sn_kernel not in SN_KERNELS:
            raise ValueError(f"sn_kernel must be one of {SN_KERNELS}, got {self.sn_kernel!r}")
        if self.progress is not None and not isinstance(self.progress, (bool, np.bool_)):
            raise TypeError(f"progress must be a bool or None, got {type(self.progress).__name__}")
        if self.callback is not None and not callable(self.callback):
            raise TypeError(f"callback must be callable or None, got "
                            f"{type(self.callback).__name__}")
        return self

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
                           progress=self.progress, matching=self.matching, score=self.score,
                           dmd=self.dmd_kernel)

    def autoencoder_config(self, K):
        return AutoencoderConfig(K=K, hidden=self.hidden, horizon=self.horizon,
                                 weights=tuple(self.loss_weights), max_epochs=self.pretrain_epochs,
                                 patience=self.pretrain_patience, batch_size=self.sn_batch_size,
                                 kernel=self.sn_kernel)

    def to_json(self):
        d = dataclasses.asdict(self)
        d["callback"] = None
        if d["extra_poles"] is not None:
            d["extra_poles"] = [[complex(p).real, complex(p).imag] for p in d["extra_poles"]]
        op = d["operating_point"]
        if op is not None and not isinstance(op, str):
            d["operating_point"] = [np.asarray(v, dtype=float).ravel().tolist() for v in op]
        return d


def _check_int(value, name, minimum):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    value = int(value)
    if value < minimum:
        if minimum == 1:
            raise ValueError(f"{name} must be positive, got {value}")
        if minimum == 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    return value


def _check_real(value, name, allow_inf=False):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    value = float(value)
    if np.isnan(value) or (np.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {value}")
    return value
