"""The training engine: batched closed-loop rollouts and REINFORCE with early stopping.

This is Algorithm 1 of Iwata & Kawahara, run for ``P`` independent policies
at once. One epoch is, for every policy still training: ``batch_size``
closed-loop runs with Gaussian exploration (all runs of all policies in one
compiled call, :class:`~koopman_place.simulator.FastSimulator`), the reward
of each run from Hankel DMD (one batched eigendecomposition), the REINFORCE
loss from the log-probabilities of all recorded ``(y_t, u_t)`` and its
gradient (written out by hand, :func:`_policy_gradient_grads`, and carried
to the parameters by the policy's own chain rule), and a masked, batched
Adam step. Inside the loop nothing is re-validated: inputs are checked once
per call, and the unchecked paths of :mod:`~koopman_place.dmd` and
:mod:`~koopman_place.acker` do the work. Every ``eval_every`` epochs the
deterministic policies run on a fixed validation set; the best parameters
are kept and a policy stops after ``patience`` epochs without improvement.
"""

import dataclasses
import math
import sys
import time
import warnings

import numpy as np
import torch

from ._validation import check_factor, check_hankel_rank, check_pole_batch
from .dmd import (
    DMD_KERNELS,
    MATCHINGS,
    _eigenvalue_error_unchecked,
    _hankel_dmd_eigvals_kernel,
    eigenvalue_error,
    hankel_dmd_eigvals,
)
from .nn import batch_of_two, flatten_layers, mlp_forward
from .optim import BatchedAdam, select_policies
from .simulator import fast_simulator

__all__ = ["TrainConfig", "TrainResult", "train_policy_gradient",
           "policy_gradient_loss", "closed_loop_runs", "evaluate_policies", "run_rngs",
           "default_sigma"]

# Where the REINFORCE gradient is computed (TrainConfig.score, DesignOptions.score).
SCORES = ("compiled", "torch")


def default_sigma(plant):
    """Exploration std of the paper: ``sigma^2`` = half the width of the control bound."""
    lo, hi = plant.input_bounds
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"system {plant.name!r} has no finite input bounds, so the paper's "
                         f"exploration noise (sigma^2 = half the bound width) is undefined; "
                         f"give sigma explicitly")
    return np.sqrt((hi - lo) / 2.0)


@dataclasses.dataclass
class TrainConfig:
    """Settings of policy-gradient training; defaults follow the paper.

    Attributes
    ----------
    max_epochs : int
        At most this many epochs (paper: 10,000).
    batch_size : int
        Closed-loop runs per policy per epoch (paper: 10).
    lr : float
        Adam learning rate (paper: 1e-3).
    gamma : float
        Discount factor (paper: 0.99); the return of step t is
        ``gamma^(T-1-t) r`` for a reward ``r`` given at the last step.
    sigma : float or array_like or None
        Exploration standard deviation per input. None: the paper's
        ``sigma^2`` = half the width of the control bound (u in [-5, 5]
        gives sigma = sqrt(5)).
    T : int
        Samples per run (paper: 200).
    delay : int
        Hankel DMD delay (paper: 5). The DMD rank is the number of target poles.
    eval_every : int
        Epochs between validations, E (our choice: 20; decision D7 of the README).
    patience : int
        Stop a policy after this many epochs without a validation
        improvement (our choice: 2,000 epochs, i.e. 100 validations).
    n_validation : int
        Fixed validation runs per policy (our choice: 20).
    min_delta : float
        A validation error must drop by more than this to count as an improvement.
    max_cond : float
        Ackermann steps whose controllability matrix is worse conditioned are skipped.
    progress : bool or None
        Show a tqdm progress bar (with an ETA against `max_epochs`, which
        early stopping may beat) once training has run for a few seconds.
        None (default): only when standard error is a terminal.
    matching : {"nearest", "one-to-one"}
        How the reward matches target poles to DMD eigenvalues
        (:func:`~koopman_place.dmd.eigenvalue_error`); the paper's is "nearest".
    score : {"compiled", "torch"}
        Where the REINFORCE gradient is computed. "compiled" (default): the
        compiled rollout accumulates each run's discounted score function
        (:meth:`~koopman_place.simulator.FastSimulator.closed_loop_score`),
        so the gradient needs no second pass over the runs. "torch": the
        policy is evaluated again on the recorded runs in torch and
        back-propagated by hand. Both compute the same gradient, equal to
        rounding; "torch" is also used without a C compiler.
    dmd : {"compiled", "torch"}
        How the reward's Hankel DMD is computed (decision D25 of the README):
        by the compiled kernel (default; the same algorithm, equal to
        rounding) or by the torch path of
        :func:`~koopman_place.dmd.hankel_dmd_eigvals`.
    backtrack : float or None
        Decision D29 of the README (paper: None, no backtrack). A policy that
        has improved on its start at least once and whose validation error
        then exceeds `backtrack` times its best goes back to its best
        parameters, with fresh Adam moments and its learning rate times
        `lr_decay`; the stopping rule (`patience`) is unchanged.
    lr_decay : float
        Factor on a policy's learning rate at each backtrack, in (0, 1].
    """

    max_epochs: int = 10_000
    batch_size: int = 10
    lr: float = 1e-3
    gamma: float = 0.99
    sigma: object = None
    T: int = 200
    delay: int = 5
    eval_every: int = 20
    patience: int = 2_000
    n_validation: int = 20
    min_delta: float = 0.0
    max_cond: float = 1e8
    progress: object = None
    matching: str = "nearest"
    score: str = "compiled"
    dmd: str = "compiled"
    backtrack: object = None
    lr_decay: float = 0.5

    def __post_init__(self):
        if not isinstance(self.matching, str) or self.matching not in MATCHINGS:
            raise ValueError(f"matching must be one of {MATCHINGS}, got {self.matching!r}")
        if not isinstance(self.score, str) or self.score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {self.score!r}")
        if not isinstance(self.dmd, str) or self.dmd not in DMD_KERNELS:
            raise ValueError(f"dmd must be one of {DMD_KERNELS}, got {self.dmd!r}")
        for name in ("max_epochs", "batch_size", "T", "delay", "eval_every", "patience",
                     "n_validation"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(v).__name__}")
            if v < (0 if name in ("max_epochs", "patience") else 1):
                raise ValueError(f"{name} must be positive, got {v}")
        if self.batch_size < 2:
            raise ValueError("batch_size must be at least 2: the baseline is the batch mean")
        if not (0 < self.gamma <= 1):
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive and finite, got {self.lr}")
        if self.T <= self.delay:
            raise ValueError(f"T ({self.T}) must exceed delay ({self.delay})")
        if self.backtrack is not None:
            check_factor(self.backtrack, "backtrack", 1, low_open=True)
        check_factor(self.lr_decay, "lr_decay", 0, 1, low_open=True)
        if self.progress is not None and not isinstance(self.progress, (bool, np.bool_)):
            raise TypeError(f"progress must be None, True or False, got "
                            f"{type(self.progress).__name__}")

    def show_progress(self):
        """Whether to show the progress bar: `progress`, or if None, whether stderr is a terminal."""
        if self.progress is not None:
            return bool(self.progress)
        try:
            return sys.stderr.isatty()
        except (AttributeError, ValueError):      # replaced or closed stderr
            return False

    def resolved_sigma(self, plant):
        """The exploration std as an array of length J."""
        if self.sigma is None:
            return default_sigma(plant)
        s = np.broadcast_to(np.asarray(self.sigma, dtype=float), (plant.n_inputs,)).copy()
        if not (np.isfinite(s).all() and (s > 0).all()):
            raise ValueError(f"sigma must be positive and finite, got {self.sigma!r}")
        return s


@dataclasses.dataclass
class TrainResult:
    """Outcome of training one policy.

    Attributes
    ----------
    params : dict of numpy.ndarray
        The best parameters (lowest validation error), per name.
    best_validation_error : float
    best_epoch : int
        Epoch whose parameters were kept (0 = the initial parameters).
    stop_epoch : int
        Number of epochs trained.
    stop_reason : str
        ``"patience"``, ``"max_epochs"``, ``"callback"`` or ``"interrupted"``
        (Ctrl-C: training stops and the best parameters so far are returned).
    n_skipped : int
        Steps skipped because the loss or a gradient was not finite or the
        Ackermann solve was ill-conditioned.
    history : dict of numpy.ndarray
        ``epoch``, ``mean_reward`` (training batch), ``wall_time`` per epoch;
        ``validation_epoch`` and ``validation_error`` per validation.
    """

    params: dict
    best_validation_error: float
    best_epoch: int
    stop_epoch: int
    stop_reason: str
    n_skipped: int
    history: dict


def run_rngs(seeds, stream):
    """One generator per policy for a named stream, independent of the batch it trains in."""
    tags = {"train": 1, "validation": 2, "evaluation": 3, "selection": 4, "check": 5}
    return [np.random.default_rng([int(s), tags[stream]]) for s in seeds]


def _draw(plant, rngs, n_runs, T, sigma=None):
    """Initial states, measurement noise and (optionally) exploration noise for each policy's runs."""
    P, n, D = len(rngs), plant.n_states, plant.n_outputs
    x0 = np.empty((P * n_runs, n))
    ey = np.empty((P * n_runs, T, D))
    eu = None if sigma is None else np.empty((P * n_runs, T - 1, plant.n_inputs))
    # One vectorised draw per policy, each from its own generator, so a
    # policy's runs do not depend on which other policies share the batch;
    # the draws land in place, in the order x0, ey, eu of each generator.
    for i, rng in enumerate(rngs):
        rows = slice(i * n_runs, (i + 1) * n_runs)
        x0[rows] = plant.sample_initial_states(n_runs, rng)
        plant.measurement_noise(rng, n_runs, T, out=ey[rows])
        if eu is not None:
            rng.standard_normal(out=eu[rows])
    if eu is not None:
        eu *= sigma
    return x0, ey, eu


def closed_loop_runs(plant, policy, x0, T, policy_index=None, ey=None, eu=None):
    """Closed-loop runs of a policy batch on the fast compiled path.

    Parameters
    ----------
    plant : systems.ControlSystem
    policy : PolicyBatch
    x0 : numpy.ndarray, shape (N, n)
    T : int
    policy_index : numpy.ndarray of int, shape (N,), optional
        Policy of each run (default: all policy 0).
    ey, eu : numpy.ndarray, optional
        Measurement noise ``(N, T, D)`` and exploration noise ``(N, T-1, J)``.

    Returns
    -------
    Y, U, X : numpy.ndarray
        ``(N, T, D)``, ``(N, T-1, J)`` (policy outputs before clipping),
        ``(N, T, n)``.
    """
    sim = fast_simulator(plant, policy.layer_sizes)
    return sim.closed_loop(x0, policy.theta(), T, policy_index, ey, eu)


def _errors(Y, targets_per_run, delay, matching="nearest", dmd="compiled"):
    """Eigenvalue error of each run: ``Y (N, T, D)`` against its targets ``(N, K)`` -> ``(N,)`` numpy.

    Y comes from the simulator, the targets were checked once by the caller:
    valid input takes the unchecked path of :mod:`koopman_place.dmd` (on the
    compiled DMD kernel unless ``dmd="torch"``, decision D25), and anything
    else the public functions, which raise the usual errors.
    """
    Yt = torch.from_numpy(Y) if isinstance(Y, np.ndarray) else Y
    t = (targets_per_run if torch.is_tensor(targets_per_run)
         else torch.from_numpy(np.ascontiguousarray(targets_per_run, dtype=np.complex128)))
    K = t.shape[-1]
    T, D = Yt.shape[-2:]
    fast = (Yt.dtype == torch.float64 and Yt.numel() > 0 and delay < T
            and K <= min(D * delay, T - delay) and bool(np.isfinite(Yt.numpy()).all()))
    if not fast:
        return eigenvalue_error(t, hankel_dmd_eigvals(Yt, delay=delay, rank=K, kernel=dmd),
                                matching=matching).numpy()
    return _eigenvalue_error_unchecked(t, _hankel_dmd_eigvals_kernel(Yt, delay, K, dmd),
                                       matching).numpy()


def evaluate_policies(plant, policy, targets, n_runs=50, seed=123, T=200, delay=5,
                      matching="nearest", dmd="torch"):
    """Eigenvalue errors of deterministic closed-loop runs, ``(P, n_runs)``.

    Every policy runs from the same initial states with the same measurement
    noise (drawn from `seed`), so policies and methods are compared on
    paired runs.

    Parameters
    ----------
    plant : systems.ControlSystem
    policy : PolicyBatch
    targets : array_like, shape (K,) or (P, K)
    n_runs : int, default 50
    seed : int or numpy.random.Generator, default 123
    T, delay : int
    matching : {"nearest", "one-to-one"}, default "nearest"
        Pole matching of :func:`~koopman_place.dmd.eigenvalue_error`.
    dmd : {"torch", "compiled"}, default "torch"
        Hankel DMD of the runs: the reference torch path of
        :func:`~koopman_place.dmd.hankel_dmd_eigvals` (default, so every
        reported error is the reference's), or the compiled kernel of the
        training reward (decision D25), equal to rounding.
    """
    if not isinstance(matching, str) or matching not in MATCHINGS:
        raise ValueError(f"matching must be one of {MATCHINGS}, got {matching!r}")
    if not isinstance(dmd, str) or dmd not in DMD_KERNELS:
        raise ValueError(f"dmd must be one of {DMD_KERNELS}, got {dmd!r}")
    P = policy.n_policies
    targets = check_pole_batch(np.broadcast_to(np.asarray(targets, dtype=complex),
                                               (P, np.shape(targets)[-1])), name="targets")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    x0 = plant.sample_initial_states(n_runs, rng)
    ey = plant.measurement_noise(rng, n_runs, T)
    pidx = np.repeat(np.arange(P), n_runs)
    Y, _, _ = closed_loop_runs(plant, policy, np.tile(x0, (P, 1)), T, pidx, np.tile(ey, (P, 1, 1)))
    return _errors(Y, targets[pidx], delay, matching, dmd).reshape(P, n_runs)


def policy_gradient_loss(layers, Y, U, rewards, sigma, gamma):
    """REINFORCE loss of each policy for one batch of runs (Algorithm 1 of the paper).

    The reward ``r`` comes at the last step, so the return of step ``t`` is
    ``R_t = gamma^(T-1-t) r`` and the baseline is the batch mean of ``R_t``;
    the advantage is ``gamma^(T-1-t) (r - mean(r))``. The loss is
    ``-(1/B) sum_runs sum_t A_t log N(u_t; mean(y_t), sigma^2)``, whose
    gradient estimates ``-(B-1)/B`` times the gradient of the expected
    reward when ``gamma = 1``.

    Parameters
    ----------
    layers : list of (W, b)
        Mean of each policy as stacked MLP layers (differentiable), ``P`` policies.
    Y : torch.Tensor, shape (P, B, T, D)
    U : torch.Tensor, shape (P, B, T-1, J)
        Sampled controls, before clipping.
    rewards : torch.Tensor, shape (P, B)
    sigma : torch.Tensor, shape (J,)
    gamma : float

    Returns
    -------
    torch.Tensor, shape (P,)
    """
    P, B, T, D = Y.shape
    J = U.shape[-1]
    mean = mlp_forward(layers, Y[:, :, :-1].reshape(P, B * (T - 1), D)).reshape(P, B, T - 1, J)
    logp = -0.5 * (((U - mean) / sigma) ** 2).sum(-1)
    discount = gamma ** torch.arange(T - 2, -1, -1, dtype=torch.float64)
    adv = (rewards - rewards.mean(dim=1, keepdim=True)).unsqueeze(-1) * discount
    return -(adv * logp).sum(-1).mean(-1)


def _policy_gradient_grads(layers, Y, U, rewards, sigma, discount):
    """:func:`policy_gradient_loss` and its gradient in the layers, without autograd.

    The loss of small policies is a few dozen tensor operations, and the
    autograd graph over them costs more than the arithmetic. This evaluates
    the same loss and back-propagates by hand with the operations autograd
    would run, in the same order.

    Parameters
    ----------
    layers : list of (W, b)
        Detached layers of ``P`` policies.
    Y, U, rewards, sigma :
        As :func:`policy_gradient_loss`.
    discount : torch.Tensor, shape (T-1,)
        ``gamma^(T-2-t)``.

    Returns
    -------
    loss : torch.Tensor, shape (P,)
    grads : list of (dW, db)
        The gradient of ``loss.sum()``, shaped like `layers`.
    """
    P, B, T, D = Y.shape
    J = U.shape[-1]
    single = P == 1
    x = Y[:, :, :-1].reshape(P, B * (T - 1), D)
    adv = (rewards - rewards.mean(dim=1, keepdim=True)).unsqueeze(-1) * discount
    if single:
        # As in mlp_forward: a batch of one would take another (GEMM) rounding path.
        x, *flat = batch_of_two(x, *[t for layer in layers for t in layer])
        layers = list(zip(flat[::2], flat[1::2]))
    hs = [x]
    last = len(layers) - 1
    for i, (W, b) in enumerate(layers):
        h = torch.baddbmm(b.unsqueeze(1), hs[-1], W.transpose(1, 2))
        hs.append(torch.relu(h) if i < last else h)
    mean = hs.pop()
    if single:
        mean = mean[:1]
    q = (U - mean.reshape(P, B, T - 1, J)) / sigma
    loss = -(adv * (-0.5 * (q ** 2).sum(-1))).sum(-1).mean(-1)
    # d loss / d mean: -(1/B) adv d logp / d mean, with d logp / d mean = q / sigma.
    g = ((adv * (-1.0 / B)).unsqueeze(-1) * q / sigma).reshape(P, B * (T - 1), J)
    if single:
        g = torch.cat([g, torch.zeros_like(g)])
    grads = []
    for i in range(last, -1, -1):
        W, _ = layers[i]
        h = hs[i]
        grads.append((torch.bmm(h.mT, g).mT, g.sum(1)))
        if i > 0:
            # With one output the product is an outer product, exact either way.
            g = g * W if g.shape[-1] == 1 else torch.bmm(g, W)
            g = torch.ops.aten.threshold_backward(g, h, 0)
    grads = grads[::-1]
    if single:
        grads = [(dW[:1], db[:1]) for dW, db in grads]
    return loss, grads


def _score_grads(layers, S, rewards):
    """The REINFORCE loss and gradient from the compiled rollout's per-run scores.

    Parameters
    ----------
    layers : list of (W, b)
        Layers of the ``P`` policies (for their shapes).
    S : torch.Tensor, shape (P, B, n_theta + 1)
        :meth:`~koopman_place.simulator.FastSimulator.closed_loop_score` per
        policy: the discounted score in the flattened parameters
        (:func:`~koopman_place.nn.flatten_layers`), then the discounted sum
        of log-densities.
    rewards : torch.Tensor, shape (P, B)

    Returns
    -------
    loss, grads :
        As :func:`_policy_gradient_grads`: the loss is
        ``-(1/B) sum_b (r_b - mean r) sum_t gamma^(T-2-t) log p_bt``, so its
        gradient is the same weighted sum of the scores.
    """
    P, B = rewards.shape
    adv = rewards - rewards.mean(dim=1, keepdim=True)
    w = adv * (-1.0 / B)
    loss = (w * S[..., -1]).sum(1)
    # The product einsum would form ("pb,pbk->pk"), bit for bit, without its parsing.
    flat = torch.bmm(w.unsqueeze(1), S[..., :-1]).squeeze(1)
    grads, k = [], 0
    for W, b in layers:
        nW, nb = W[0].numel(), b.shape[-1]
        grads.append((flat[:, k:k + nW].reshape(W.shape), flat[:, k + nW:k + nW + nb]))
        k += nW + nb
    return loss, grads


def train_policy_gradient(plant, policy, targets, seeds, config=None, callback=None):
    """Train a batch of policies by REINFORCE with early stopping.

    Parameters
    ----------
    plant : systems.ControlSystem
    policy : PolicyBatch
        ``P`` policies, trained in place; on return each holds its best
        (validation) parameters.
    targets : array_like, shape (K,) or (P, K)
        Target eigenvalues of each policy's reward (conjugate-closed).
    seeds : sequence of int, length P
        Seed of each policy's training and validation draws. The same seed
        gives the same result, whatever else is in the batch (up to
        floating-point summation order in batched kernels).
    config : TrainConfig, optional
    callback : callable, optional
        Called after every epoch as ``callback(info)`` with a dict
        (``epoch``, ``active``, ``mean_reward``, ``best_validation_error``,
        ``n_skipped``); returning True stops training.

    Returns
    -------
    list of TrainResult
        One per policy.
    """
    config = TrainConfig() if config is None else config
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    P = policy.n_policies
    seeds = [int(s) for s in np.atleast_1d(seeds)]
    if len(seeds) != P:
        raise ValueError(f"seeds must hold one seed per policy ({P}), got {len(seeds)}")
    K = np.shape(targets)[-1]
    targets = check_pole_batch(np.broadcast_to(np.asarray(targets, dtype=complex), (P, K)),
                               name="targets")
    state = _TrainState(plant, policy, targets, seeds, config)
    state.validate(0)
    bar = _progress_bar(config, P)
    try:
        while state.epoch < config.max_epochs and state.active.any():
            state.step()
            if state.epoch % config.eval_every == 0 or state.epoch == config.max_epochs:
                state.validate(state.epoch)
                if bar is not None:
                    bar.set_postfix(active=int(state.active.sum()),
                                    best_val=float(np.min(state.best_err)), refresh=False)
            if bar is not None:
                bar.update(1)
            if callback is not None and callback(state.info()):
                state.stop_active("callback")
                break
    except KeyboardInterrupt:
        # Long jobs lose nothing: keep the best parameters found so far.
        warnings.warn(f"training interrupted at epoch {state.epoch}; returning the best "
                      f"parameters so far", RuntimeWarning, stacklevel=2)
        state.stop_active("interrupted")
    finally:
        if bar is not None:
            bar.close()
    return state.results()


def _progress_bar(config, P):
    if not config.show_progress():
        return None
    from tqdm.auto import tqdm
    # delay: short designs (tests, examples) finish before a bar would appear.
    return tqdm(total=config.max_epochs, desc=f"training {P} polic{'y' if P == 1 else 'ies'}",
                unit="epoch", delay=3.0, file=sys.stderr, dynamic_ncols=True)


class _TrainState:
    """Everything one call of :func:`train_policy_gradient` keeps between epochs.

    Per policy: the best parameters so far, their validation error and
    epoch, whether it is still training, why and when it stopped, skipped
    steps and its histories. :meth:`step` runs one epoch of the active
    policies, :meth:`validate` one validation, :meth:`results` packs up.
    """

    def __init__(self, plant, policy, targets, seeds, config):
        P = policy.n_policies
        self.plant, self.policy, self.config, self.P = plant, policy, config, P
        T = config.T
        K, D = targets.shape[-1], plant.n_outputs
        check_hankel_rank(K, D, config.delay, T)
        self.targets = torch.from_numpy(np.ascontiguousarray(targets))
        self.sigma = config.resolved_sigma(plant)
        self.sigma_t = torch.as_tensor(self.sigma, dtype=torch.float64)
        self.discount = config.gamma ** torch.arange(T - 2, -1, -1, dtype=torch.float64)
        # One compiled library serves the validation runs and, with the score, the training runs.
        self.sim = fast_simulator(plant, policy.layer_sizes, score=config.score == "compiled")
        self.score_sim = self.sim if self.sim.score else None
        self.train_rngs = run_rngs(seeds, "train")
        self.x0_val, self.ey_val, _ = _draw(plant, run_rngs(seeds, "validation"),
                                            config.n_validation, T)

        self.params = list(policy.params.values())
        self.opt = BatchedAdam(self.params, lr=config.lr)
        # One learning rate per policy (a column, so Adam's update broadcasts it), lowered by
        # backtracks (D29); a column of one value gives the scalar rate's steps bit for bit.
        self.opt.lr = np.full((P, 1), float(config.lr))
        self.backtrack_epochs = [[] for _ in range(P)]
        self.best = [p.detach().clone() for p in self.params]
        self.best_err = np.full(P, np.inf)
        self.best_epoch = np.zeros(P, dtype=np.int64)
        self.active = np.ones(P, dtype=bool)
        self.stop_epoch = np.zeros(P, dtype=np.int64)
        self.stop_reason = np.array(["max_epochs"] * P, dtype=object)
        self.n_skipped = np.zeros(P, dtype=np.int64)
        # Histories as (P, epochs) arrays: NaN where a policy had stopped.
        self.hist_reward = np.full((P, config.max_epochs), np.nan)
        self.hist_time = np.full(config.max_epochs, np.nan)
        n_checks = config.max_epochs // config.eval_every + 2
        self.val_error = np.full((P, n_checks), np.nan)
        self.val_epoch = np.zeros(n_checks, dtype=np.int64)
        self.n_val_done = 0
        self.epoch = 0
        self.t_start = time.perf_counter()
        self._batch = None

    # ------------------------------------------------------------ an epoch
    def _active_batch(self):
        """Index arrays of the active policies, rebuilt only when the active set changes."""
        key = self.active.tobytes()
        if self._batch is None or self._batch["key"] != key:
            idx = np.flatnonzero(self.active)
            pidx = np.repeat(idx, self.config.batch_size)
            self._batch = {"key": key, "idx": idx, "all": len(idx) == self.P,
                           "sel": torch.from_numpy(idx), "pidx": pidx,
                           "targets": self.targets[torch.from_numpy(pidx)]}
        return self._batch

    def step(self):
        """One epoch of the active policies: rollouts, rewards, gradient, masked Adam step."""
        self.epoch += 1
        cfg, P = self.config, self.P
        B, T = cfg.batch_size, cfg.T
        batch = self._active_batch()
        idx, sel = batch["idx"], batch["sel"]
        Pa = len(idx)
        layers, ok, backward = self.policy._training_layers()
        x0, ey, eu = _draw(self.plant, [self.train_rngs[p] for p in idx], B, T, self.sigma)
        theta = flatten_layers(layers)
        if self.score_sim is not None:
            Y, U, _, S = self.score_sim.closed_loop_score(x0, theta, T, cfg.gamma, self.sigma,
                                                          batch["pidx"], ey, eu)
        else:
            Y, U, _ = self.sim.closed_loop(x0, theta, T, batch["pidx"], ey, eu)
        err = _errors(Y, batch["targets"], cfg.delay, cfg.matching, cfg.dmd)
        rewards = torch.from_numpy(-err.reshape(Pa, B))

        if not batch["all"]:
            layers = [(W[sel], b[sel]) for W, b in layers]
        if self.score_sim is not None:
            loss, grads = _score_grads(layers, torch.from_numpy(S).view(Pa, B, -1), rewards)
        else:
            loss, grads = _policy_gradient_grads(
                layers, torch.from_numpy(Y).view(Pa, B, T, -1),
                torch.from_numpy(U).view(Pa, B, T - 1, -1), rewards, self.sigma_t, self.discount)
        if not batch["all"]:
            grads = [(_scatter(dW, sel, P), _scatter(db, sel, P)) for dW, db in grads]
        self.opt.zero_grad()
        backward(grads)
        flat = self.opt.flat_grad()
        if batch["all"]:
            # The same tests as below, on (P,) numpy views: a fraction of the tensor ops' cost.
            step_ok = (np.isfinite(loss.numpy()) & np.isfinite(flat.numpy()).all(1)
                       & ok.numpy())
            self.opt.step(step_ok, flat)
            self.n_skipped[idx] += ~step_ok
        else:
            finite = torch.isfinite(loss) & torch.isfinite(flat[sel]).all(1)
            step_ok = finite & ok[sel]
            mask = torch.zeros(P, dtype=torch.bool)
            mask[sel] = step_ok
            self.opt.step(mask, flat)
            self.n_skipped[idx] += (~step_ok).numpy()

        self.hist_time[self.epoch - 1] = time.perf_counter() - self.t_start
        mean_r = rewards.mean(1).numpy()
        self.hist_reward[idx, self.epoch - 1] = mean_r
        self.stop_epoch[self.active] = self.epoch
        self.last_mean_reward = mean_r

    def info(self):
        """What the callback sees after an epoch (and its validation, if any)."""
        return {"epoch": self.epoch, "active": self.active.copy(),
                "mean_reward": self.last_mean_reward, "best_validation_error": self.best_err.copy(),
                "n_skipped": self.n_skipped.copy()}

    # ---------------------------------------------------------- validation
    def validate(self, epoch):
        """Deterministic runs on the fixed validation set; keep improvements, stop stale policies."""
        cfg, n_val = self.config, self.config.n_validation
        idx = np.flatnonzero(self.active)
        pidx = np.repeat(idx, n_val)
        rows = (pidx * n_val) + np.tile(np.arange(n_val), len(idx))
        Y, _, _ = self.sim.closed_loop(self.x0_val[rows], self.policy.theta(), cfg.T, pidx,
                                       self.ey_val[rows])
        err = _errors(Y, self.targets[torch.from_numpy(pidx)], cfg.delay, cfg.matching,
                      cfg.dmd).reshape(
            len(idx), n_val).mean(1)
        improved = np.zeros(self.P, dtype=bool)
        improved[idx] = err < self.best_err[idx] - cfg.min_delta
        self.val_epoch[self.n_val_done] = epoch
        self.val_error[idx, self.n_val_done] = err
        self.n_val_done += 1
        if improved.any():
            self.best_err[improved] = err[improved[idx]]
            self.best_epoch[improved] = epoch
            mask = torch.from_numpy(improved)
            with torch.no_grad():
                # One list assignment, so an interrupt never leaves a half-updated best.
                self.best[:] = [select_policies(mask, p, b) for b, p in zip(self.best, self.params)]
        if cfg.backtrack is not None:
            back = np.zeros(self.P, dtype=bool)
            # Only after an improvement: a start's first moves may cross worse ground. A
            # non-finite validation error is a cliff as well.
            back[idx] = (~(err <= cfg.backtrack * self.best_err[idx]) & (self.best_epoch[idx] > 0))
            if back.any():
                self.opt.restore(back, self.best)
                self.opt.lr[back] *= cfg.lr_decay
                for p in np.flatnonzero(back):
                    self.backtrack_epochs[p].append(epoch)
        stale = self.active & (epoch - self.best_epoch >= cfg.patience) & (epoch > 0)
        self.stop_reason[stale] = "patience"
        self.stop_epoch[stale] = epoch
        self.active &= ~stale

    def stop_active(self, reason):
        self.stop_reason[self.active] = reason

    # -------------------------------------------------------------- results
    def results(self):
        """Load the best parameters into the policy and return one TrainResult per policy."""
        with torch.no_grad():
            for b, p in zip(self.best, self.params):
                p.copy_(b)
        names = list(self.policy.params)
        k = self.n_val_done
        out = []
        for p in range(self.P):
            n, checks = int(self.stop_epoch[p]), ~np.isnan(self.val_error[p, :k])
            out.append(TrainResult(
                params={name: self.policy.params[name][p].detach().numpy().copy()
                        for name in names},
                best_validation_error=float(self.best_err[p]), best_epoch=int(self.best_epoch[p]),
                stop_epoch=n, stop_reason=str(self.stop_reason[p]),
                n_skipped=int(self.n_skipped[p]),
                history={"epoch": np.arange(1, n + 1, dtype=np.int64),
                         "mean_reward": self.hist_reward[p, :n].copy(),
                         "wall_time": self.hist_time[:n].copy(),
                         "validation_epoch": self.val_epoch[:k][checks].copy(),
                         "validation_error": self.val_error[p, :k][checks].copy(),
                         "backtrack_epoch": np.array(self.backtrack_epochs[p], dtype=np.int64)}))
        return out


def _scatter(g, sel, P):
    """A ``(P, ...)`` gradient that is `g` at rows `sel` and zero elsewhere."""
    full = g.new_zeros((P,) + tuple(g.shape[1:]))
    full[sel] = g
    return full
