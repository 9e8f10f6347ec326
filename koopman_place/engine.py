"""The training engine: batched closed-loop rollouts and REINFORCE with early stopping.

This is Algorithm 1 of Iwata & Kawahara, run for ``P`` independent policies
at once. One epoch is, for every policy still training: ``batch_size``
closed-loop runs with Gaussian exploration (all runs of all policies in one
compiled call, :class:`~koopman_place.simulator.FastSimulator`), the reward
of each run from Hankel DMD (one batched SVD), the REINFORCE loss from the
log-probabilities of all recorded ``(y_t, u_t)`` (one vectorised torch
call), and a masked, batched Adam step. Every ``eval_every`` epochs the
deterministic policies run on a fixed validation set; the best parameters
are kept and a policy stops after ``patience`` epochs without improvement.
"""

import dataclasses
import math
import time
import warnings

import numpy as np
import torch

from ._validation import check_pole_batch
from .dmd import MATCHINGS, eigenvalue_error, hankel_dmd_eigvals
from .nn import flatten_layers, mlp_forward
from .optim import BatchedAdam
from .simulator import fast_simulator

__all__ = ["TrainConfig", "TrainResult", "train_policy_gradient",
           "policy_gradient_loss", "closed_loop_runs", "evaluate_policies", "run_rngs",
           "default_sigma"]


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
    progress : bool
        Show a tqdm progress bar.
    matching : {"nearest", "one-to-one"}
        How the reward matches target poles to DMD eigenvalues
        (:func:`~koopman_place.dmd.eigenvalue_error`); the paper's is "nearest".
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
    progress: bool = False
    matching: str = "nearest"

    def __post_init__(self):
        if not isinstance(self.matching, str) or self.matching not in MATCHINGS:
            raise ValueError(f"matching must be one of {MATCHINGS}, got {self.matching!r}")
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
    tags = {"train": 1, "validation": 2, "evaluation": 3}
    return [np.random.default_rng([int(s), tags[stream]]) for s in seeds]


def _draw(plant, rngs, n_runs, T, sigma=None):
    """Initial states, measurement noise and (optionally) exploration noise for each policy's runs."""
    x0, ey, eu = [], [], []
    # One vectorised draw per policy, each from its own generator, so a
    # policy's runs do not depend on which other policies share the batch.
    for rng in rngs:
        x0.append(plant.sample_initial_states(n_runs, rng))
        ey.append(plant.measurement_noise(rng, n_runs, T))
        if sigma is not None:
            eu.append(sigma * rng.standard_normal((n_runs, T - 1, plant.n_inputs)))
    cat = np.concatenate
    return cat(x0), cat(ey), (cat(eu) if sigma is not None else None)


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


def _errors(Y, targets_per_run, delay, matching="nearest"):
    lam = hankel_dmd_eigvals(torch.from_numpy(Y), delay=delay, rank=targets_per_run.shape[-1])
    return eigenvalue_error(torch.from_numpy(np.ascontiguousarray(targets_per_run)), lam,
                            matching=matching).numpy()


def evaluate_policies(plant, policy, targets, n_runs=50, seed=123, T=200, delay=5,
                      matching="nearest"):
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
    """
    if not isinstance(matching, str) or matching not in MATCHINGS:
        raise ValueError(f"matching must be one of {MATCHINGS}, got {matching!r}")
    P = policy.n_policies
    targets = check_pole_batch(np.broadcast_to(np.asarray(targets, dtype=complex),
                                               (P, np.shape(targets)[-1])), name="targets")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    x0 = plant.sample_initial_states(n_runs, rng)
    ey = plant.measurement_noise(rng, n_runs, T)
    pidx = np.repeat(np.arange(P), n_runs)
    Y, _, _ = closed_loop_runs(plant, policy, np.tile(x0, (P, 1)), T, pidx, np.tile(ey, (P, 1, 1)))
    return _errors(Y, targets[pidx], delay, matching).reshape(P, n_runs)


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
    sigma = config.resolved_sigma(plant)
    sigma_t = torch.as_tensor(sigma, dtype=torch.float64)
    B, T, delay = config.batch_size, config.T, config.delay
    sim = fast_simulator(plant, policy.layer_sizes)

    train_rngs = run_rngs(seeds, "train")
    x0_val, ey_val, _ = _draw(plant, run_rngs(seeds, "validation"), config.n_validation, T)
    n_val = config.n_validation

    params = list(policy.params.values())
    opt = BatchedAdam(params, lr=config.lr)
    best = [p.detach().clone() for p in params]
    best_err = np.full(P, np.inf)
    best_epoch = np.zeros(P, dtype=np.int64)
    active = np.ones(P, dtype=bool)
    stop_epoch = np.zeros(P, dtype=np.int64)
    stop_reason = np.array(["max_epochs"] * P, dtype=object)
    n_skipped = np.zeros(P, dtype=np.int64)
    # Histories as (P, epochs) arrays: NaN where a policy had stopped.
    hist_reward = np.full((P, config.max_epochs), np.nan)
    hist_time = np.full(config.max_epochs, np.nan)
    n_checks = config.max_epochs // config.eval_every + 2
    val_error = np.full((P, n_checks), np.nan)
    val_epoch = np.zeros(n_checks, dtype=np.int64)
    n_val_done = 0
    t_start = time.perf_counter()

    def validate(epoch):
        nonlocal n_val_done
        idx = np.flatnonzero(active)
        theta = policy.theta()
        pidx = np.repeat(idx, n_val)
        rows = (pidx * n_val) + np.tile(np.arange(n_val), len(idx))
        Y, _, _ = sim.closed_loop(x0_val[rows], theta, T, pidx, ey_val[rows])
        err = _errors(Y, targets[pidx], delay, config.matching).reshape(len(idx), n_val).mean(1)
        improved = np.zeros(P, dtype=bool)
        improved[idx] = err < best_err[idx] - config.min_delta
        val_epoch[n_val_done] = epoch
        val_error[idx, n_val_done] = err
        n_val_done += 1
        if improved.any():
            best_err[improved] = err[improved[idx]]
            best_epoch[improved] = epoch
            mask = torch.from_numpy(improved)
            with torch.no_grad():
                # One list assignment, so an interrupt never leaves a half-updated best.
                best[:] = [torch.where(mask.view((-1,) + (1,) * (p.dim() - 1)), p, b)
                           for b, p in zip(best, params)]
        stale = active & (epoch - best_epoch >= config.patience) & (epoch > 0)
        return stale

    validate(0)
    bar = None
    if config.progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=config.max_epochs, desc=f"training {P} policies", unit="epoch")

    epoch = 0
    try:
        while epoch < config.max_epochs and active.any():
            epoch += 1
            idx = np.flatnonzero(active)
            Pa = len(idx)
            layers, ok = policy.layers()
            theta = flatten_layers(layers)
            x0, ey, eu = _draw(plant, [train_rngs[p] for p in idx], B, T, sigma)
            pidx = np.repeat(idx, B)
            Y, U, _ = sim.closed_loop(x0, theta, T, pidx, ey, eu)
            err = _errors(Y, targets[pidx], delay, config.matching).reshape(Pa, B)
            rewards = torch.from_numpy(-err)

            sel = torch.from_numpy(idx)
            layers_a = [(W[sel], b[sel]) for W, b in layers]
            loss = policy_gradient_loss(layers_a, torch.from_numpy(Y).view(Pa, B, T, -1),
                                        torch.from_numpy(U).view(Pa, B, T - 1, -1), rewards,
                                        sigma_t, config.gamma)
            opt.zero_grad()
            loss.sum().backward()
            finite = torch.isfinite(loss)
            for p in params:
                g = p.grad
                if g is not None:
                    finite = finite & torch.isfinite(g[sel].reshape(Pa, -1)).all(1)
            step_ok = finite & ok[sel]
            mask = torch.zeros(P, dtype=torch.bool)
            mask[sel] = step_ok
            opt.step(mask)
            n_skipped[idx] += (~step_ok).numpy()

            hist_time[epoch - 1] = time.perf_counter() - t_start
            mean_r = rewards.mean(1).numpy()
            hist_reward[idx, epoch - 1] = mean_r

            if epoch % config.eval_every == 0 or epoch == config.max_epochs:
                stale = validate(epoch)
                stop_reason[stale] = "patience"
                stop_epoch[stale] = epoch
                active &= ~stale
            stop_epoch[active] = epoch

            if bar is not None:
                bar.update(1)
                bar.set_postfix(active=int(active.sum()), best_val=float(np.min(best_err)))
            if callback is not None:
                info = {"epoch": epoch, "active": active.copy(), "mean_reward": mean_r,
                        "best_validation_error": best_err.copy(), "n_skipped": n_skipped.copy()}
                if callback(info):
                    stop_reason[active] = "callback"
                    break
    except KeyboardInterrupt:
        # Long jobs lose nothing: keep the best parameters found so far.
        warnings.warn(f"training interrupted at epoch {epoch}; returning the best parameters so far",
                      RuntimeWarning, stacklevel=2)
        stop_reason[active] = "interrupted"
    if bar is not None:
        bar.close()

    with torch.no_grad():
        for b, p in zip(best, params):
            p.copy_(b)
    names = list(policy.params)
    results = []
    for p in range(P):
        n, checks = int(stop_epoch[p]), ~np.isnan(val_error[p, :n_val_done])
        results.append(TrainResult(
            params={k: policy.params[k][p].detach().numpy().copy() for k in names},
            best_validation_error=float(best_err[p]), best_epoch=int(best_epoch[p]),
            stop_epoch=int(stop_epoch[p]), stop_reason=str(stop_reason[p]),
            n_skipped=int(n_skipped[p]),
            history={"epoch": np.arange(1, n + 1, dtype=np.int64),
                     "mean_reward": hist_reward[p, :n].copy(),
                     "wall_time": hist_time[:n].copy(),
                     "validation_epoch": val_epoch[:n_val_done][checks].copy(),
                     "validation_error": val_error[p, :n_val_done][checks].copy()}))
    return results
