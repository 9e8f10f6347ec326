"""Training by pathwise gradients: Adam on the exact gradient of the eigenvalue error.

Each step runs ``batch_size`` deterministic closed-loop runs per policy
(initial states and measurement noise drawn from the policy's own seed,
no exploration noise), differentiates the mean Hankel-DMD eigenvalue
error through the compiled simulator (:mod:`koopman_place.pathwise`) and
the DMD (:mod:`koopman_place.dmd_loss`), and takes a masked, batched Adam
step. Validation, early stopping and the returned
:class:`~koopman_place.engine.TrainResult` follow
:func:`~koopman_place.engine.train_policy_gradient`.
"""

import dataclasses
import math
import time
import warnings

import numpy as np
import torch

from ._validation import check_factor, check_pole_batch
from .dmd import DMD_KERNELS
from .dmd_loss import eigenvalue_loss
from .engine import TrainResult, _draw, _errors, run_rngs
from .optim import BatchedAdam, select_policies
from .pathwise import CLAMP_GRADIENTS, adjoint_simulator, closed_loop_torch, flatten_layers_torch

__all__ = ["PathwiseConfig", "koopman_policy_from_sl", "train_pathwise"]


@dataclasses.dataclass
class PathwiseConfig:
    """Settings of pathwise training.

    Attributes
    ----------
    max_steps : int
        At most this many gradient steps.
    batch_size : int
        Deterministic noisy runs per policy per step.
    lr : float
        Adam learning rate.
    T, delay : int
        Samples per run and Hankel DMD delay; the DMD rank is the number of targets.
    eval_every : int
        Steps between validations.
    patience : int
        Stop a policy after this many steps without a validation improvement.
    n_validation : int
        Fixed validation runs per policy.
    min_delta : float
        A validation error must drop by more than this to count as an improvement.
    matching : {"nearest", "one-to-one"}
        Target-to-estimate matching of the training loss (see
        :func:`koopman_place.dmd_loss.eigenvalue_loss`) and of the validation.
    backtrack : float or None
        When a policy's validation error exceeds ``backtrack`` times its best,
        the policy returns to its best parameters, its Adam moments are
        cleared and its learning rate is multiplied by `lr_decay` (the
        gradient step fell off a cliff of the loss). None: never.
    lr_decay : float
        Factor in (0, 1] applied to a policy's learning rate at each backtrack
        and each plateau decay.
    plateau_decays : int
        A policy that reaches `patience` steps without a validation
        improvement returns to its best parameters, clears its Adam moments,
        multiplies its learning rate by `lr_decay` and goes on, at most this
        many times; the next such plateau stops it. 0: the first plateau
        stops it.
    lr_schedule : {"constant", "cosine"}
        "cosine" multiplies every learning rate by ``(1 + cos(pi s / max_steps)) / 2``
        at step ``s`` (from 1 at the start to 0 at `max_steps`).
    clamp_gradient : {"exact", "straight-through", "straight-through-all"}
        Derivative of the plant's state clamp (and input clip) in the adjoint (see
        :class:`koopman_place.pathwise.AdjointSimulator`); the validation
        and the forward runs do not depend on it.
    dmd : {"compiled", "torch"}
        Hankel DMD of the validation runs (see
        :class:`koopman_place.engine.TrainConfig`); the training loss is the
        differentiable DMD of :mod:`koopman_place.dmd_loss` either way.
    """

    max_steps: int = 200
    batch_size: int = 10
    lr: float = 3e-3
    T: int = 200
    delay: int = 5
    eval_every: int = 5
    patience: int = 50
    n_validation: int = 20
    min_delta: float = 0.0
    matching: str = "nearest"
    backtrack: object = None
    lr_decay: float = 0.5
    plateau_decays: int = 0
    lr_schedule: str = "constant"
    clamp_gradient: str = "exact"
    dmd: str = "compiled"

    def __post_init__(self):
        for name in ("max_steps", "batch_size", "T", "delay", "eval_every", "patience",
                     "n_validation", "plateau_decays"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(v).__name__}")
            if v < (0 if name in ("max_steps", "patience", "plateau_decays") else 1):
                raise ValueError(f"{name} must be positive, got {v}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive and finite, got {self.lr}")
        if self.T <= self.delay:
            raise ValueError(f"T ({self.T}) must exceed delay ({self.delay})")
        if self.matching not in ("nearest", "one-to-one"):
            raise ValueError(f"matching must be 'nearest' or 'one-to-one', got {self.matching!r}")
        if self.backtrack is not None:
            check_factor(self.backtrack, "backtrack", 1)
        if self.dmd not in DMD_KERNELS:
            raise ValueError(f"dmd must be one of {DMD_KERNELS}, got {self.dmd!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        check_factor(self.lr_decay, "lr_decay", 0, 1, low_open=True)
        if self.clamp_gradient not in CLAMP_GRADIENTS:
            raise ValueError(f"clamp_gradient must be one of {CLAMP_GRADIENTS}, "
                             f"got {self.clamp_gradient!r}")


def train_pathwise(plant, policy, targets, seeds, config=None, callback=None):
    """Train a batch of policies by pathwise gradients with early stopping.

    Parameters
    ----------
    plant : systems.ControlSystem
    policy : PolicyBatch
        ``P`` policies, trained in place; on return each holds its best
        (validation) parameters.
    targets : array_like, shape (K,) or (P, K)
    seeds : sequence of int, length P
        Seed of each policy's training and validation draws; a policy's
        result does not depend on its batch-mates.
    config : PathwiseConfig, optional
    callback : callable, optional
        ``callback(info)`` after every step (``step``, ``active``, ``loss``,
        ``best_validation_error``, ``n_skipped``); returning True stops.

    Returns
    -------
    list of TrainResult
        One per policy. ``stop_epoch`` and ``best_epoch`` count steps;
        ``history["mean_reward"]`` is minus the training loss;
        ``history["n_degenerate"]`` counts runs without gradient per step;
        ``history["lr"]`` is the learning rate of each step (lowered by backtracks).

    Examples
    --------
    >>> import systems
    >>> plant = systems.vanderpol()
    >>> policy = koopman_policy_from_sl(plant, [0.9, 0.8], seed=0)
    >>> res = train_pathwise(plant, policy, [0.9, 0.8], [0],
    ...                      PathwiseConfig(max_steps=2, T=50, batch_size=2, n_validation=2))
    >>> res[0].stop_epoch
    2
    """
    config = PathwiseConfig() if config is None else config
    if not isinstance(config, PathwiseConfig):
        raise TypeError(f"config must be a PathwiseConfig, got {type(config).__name__}")
    P = policy.n_policies
    seeds = [int(s) for s in np.atleast_1d(seeds)]
    if len(seeds) != P:
        raise ValueError(f"seeds must hold one seed per policy ({P}), got {len(seeds)}")
    K = np.shape(targets)[-1]
    targets = check_pole_batch(np.broadcast_to(np.asarray(targets, dtype=complex), (P, K)),
                               name="targets")
    targets_t = torch.from_numpy(np.ascontiguousarray(targets))
    B, T, delay = config.batch_size, config.T, config.delay
    sizes = policy.layer_sizes
    sim = adjoint_simulator(plant, sizes)
    train_rngs = run_rngs(seeds, "train")
    n_val = config.n_validation
    x0_val, ey_val, _ = _draw(plant, run_rngs(seeds, "validation"), n_val, T)

    params = list(policy.params.values())
    opt = BatchedAdam(params, lr=config.lr)
    # One learning rate per policy (a column, so Adam's update broadcasts it), lowered by backtracks.
    lr = np.full((P, 1), float(config.lr))
    opt.lr = lr.copy()
    hist_lr = np.full((P, config.max_steps), np.nan)
    best = [p.detach().clone() for p in params]
    best_err = np.full(P, np.inf)
    best_step = np.zeros(P, dtype=np.int64)
    # Step since which a policy's patience counts: its best step, or its last plateau decay.
    clock = np.zeros(P, dtype=np.int64)
    decays_left = np.full(P, config.plateau_decays, dtype=np.int64)
    active = np.ones(P, dtype=bool)
    stop_step = np.zeros(P, dtype=np.int64)
    stop_reason = np.array(["max_epochs"] * P, dtype=object)
    n_skipped = np.zeros(P, dtype=np.int64)
    hist_loss = np.full((P, config.max_steps), np.nan)
    hist_deg = np.zeros((P, config.max_steps), dtype=np.int64)
    hist_time = np.full(config.max_steps, np.nan)
    n_checks = config.max_steps // config.eval_every + 2
    val_error = np.full((P, n_checks), np.nan)
    val_step = np.zeros(n_checks, dtype=np.int64)
    n_val_done = 0
    t_start = time.perf_counter()

    def validate(step):
        nonlocal n_val_done
        idx = np.flatnonzero(active)
        theta = policy.theta()
        pidx = np.repeat(idx, n_val)
        rows = pidx * n_val + np.tile(np.arange(n_val), len(idx))
        Y, _, _ = sim.forward(x0_val[rows], theta, T, pidx, ey_val[rows])
        err = _errors(Y, targets[pidx], delay, config.matching, config.dmd).reshape(
            len(idx), n_val).mean(1)
        improved = np.zeros(P, dtype=bool)
        improved[idx] = err < best_err[idx] - config.min_delta
        val_step[n_val_done] = step
        val_error[idx, n_val_done] = err
        n_val_done += 1
        if improved.any():
            best_err[improved] = err[improved[idx]]
            best_step[improved] = step
            clock[improved] = step
            mask = torch.from_numpy(improved)
            with torch.no_grad():
                best[:] = [select_policies(mask, p, b) for b, p in zip(best, params)]
        if config.backtrack is not None:
            back = np.zeros(P, dtype=bool)
            # A non-finite validation error is a cliff as well.
            back[idx] = ~(err <= config.backtrack * best_err[idx]) & np.isfinite(best_err[idx])
            if back.any():
                # Back to the best parameters, with fresh Adam moments.
                opt.restore(back, best)
                lr[back] *= config.lr_decay
        stale = active & (step - clock >= config.patience) & (step > 0)
        decay = stale & (decays_left > 0)
        if decay.any():
            opt.restore(decay, best)
            lr[decay] *= config.lr_decay
            decays_left[decay] -= 1
            clock[decay] = step
        return stale & ~decay

    validate(0)
    step = 0
    try:
        while step < config.max_steps and active.any():
            step += 1
            idx = np.flatnonzero(active)
            Pa = len(idx)
            sel = torch.from_numpy(idx)
            layers, ok = policy.layers()
            theta = flatten_layers_torch([(W[sel], b[sel]) for W, b in layers])
            x0, ey, _ = _draw(plant, [train_rngs[p] for p in idx], B, T)
            pidx = np.repeat(np.arange(Pa), B)
            opt.zero_grad()
            finite = torch.ones(Pa, dtype=torch.bool)
            try:
                Y, _ = closed_loop_torch(plant, theta, x0, T, pidx, ey, layer_sizes=sizes,
                                         clamp_gradient=config.clamp_gradient)
                Yf = Y.view(Pa, B, T, -1)
                finite_y = torch.isfinite(Yf).flatten(1).all(1)
                # Runs of a policy whose rollout diverged are replaced so the loss stays defined.
                Ys = torch.where(finite_y.view(Pa, 1, 1, 1), Yf, torch.ones((), dtype=Y.dtype))
                err, run_ok = eigenvalue_loss(Ys, targets_t[idx].unsqueeze(1), delay,
                                              config.matching)
                loss = err.mean(1)
                loss.sum().backward()
                finite = finite_y & torch.isfinite(loss)
                hist_deg[idx, step - 1] = (~run_ok).sum(1).numpy()
            except (RuntimeError, ValueError, np.linalg.LinAlgError):
                # A failed rollout or decomposition skips this step for every active policy.
                loss = torch.full((Pa,), np.nan, dtype=torch.float64)
                finite = torch.zeros(Pa, dtype=torch.bool)
                opt.zero_grad()
            for p in params:
                if p.grad is not None:
                    finite = finite & torch.isfinite(p.grad[sel].reshape(Pa, -1)).all(1)
            step_ok = finite & ok[sel]
            mask = torch.zeros(P, dtype=torch.bool)
            mask[sel] = step_ok
            with torch.no_grad():
                # A skipped policy's gradient may hold NaN; the mask ignores it, zeroing keeps it out.
                for p in params:
                    if p.grad is not None:
                        p.grad.nan_to_num_(0.0, 0.0, 0.0)
            factor = (0.5 * (1.0 + math.cos(math.pi * (step - 1) / config.max_steps))
                      if config.lr_schedule == "cosine" else 1.0)
            opt.lr = lr * factor
            hist_lr[idx, step - 1] = opt.lr[idx, 0]
            opt.step(mask)
            n_skipped[idx] += (~step_ok).numpy()
            hist_time[step - 1] = time.perf_counter() - t_start
            hist_loss[idx, step - 1] = loss.detach().numpy()

            if step % config.eval_every == 0 or step == config.max_steps:
                stale = validate(step)
                stop_reason[stale] = "patience"
                stop_step[stale] = step
                active &= ~stale
            stop_step[active] = step
            if callback is not None:
                info = {"step": step, "active": active.copy(), "loss": hist_loss[:, step - 1].copy(),
                        "best_validation_error": best_err.copy(), "n_skipped": n_skipped.copy()}
                if callback(info):
                    stop_reason[active] = "callback"
                    break
    except KeyboardInterrupt:
        warnings.warn(f"training interrupted at step {step}; returning the best parameters so far",
                      RuntimeWarning, stacklevel=2)
        stop_reason[active] = "interrupted"

    with torch.no_grad():
        for b, p in zip(best, params):
            p.copy_(b)
    names = list(policy.params)
    results = []
    for p in range(P):
        n, checks = int(stop_step[p]), ~np.isnan(val_error[p, :n_val_done])
        results.append(TrainResult(
            params={k: policy.params[k][p].detach().numpy().copy() for k in names},
            best_validation_error=float(best_err[p]), best_epoch=int(best_step[p]),
            stop_epoch=n, stop_reason=str(stop_reason[p]), n_skipped=int(n_skipped[p]),
            history={"epoch": np.arange(1, n + 1, dtype=np.int64),
                     "mean_reward": -hist_loss[p, :n].copy(),
                     "n_degenerate": hist_deg[p, :n].copy(),
                     "wall_time": hist_time[:n].copy(),
                     "validation_epoch": val_step[:n_val_done][checks].copy(),
                     "validation_error": val_error[p, :n_val_done][checks].copy(),
                     "lr": hist_lr[p, :n].copy()}))
    return results


def koopman_policy_from_sl(plant, poles, seed=0, n_sequences=100, T=200, hidden=8):
    """A Koopman policy whose ``psi`` is the identity (through its ReLU layer) and ``(A, B)`` the SL fit.

    ``psi(y) = W2 relu(W1 y)`` with ``W1 = [I; -I; 0]`` and ``W2 = [I, -I, 0]``,
    so ``K = D``; ``(A, B)`` is :func:`koopman_place.fit_linear_model` on
    ``plant.random_control_data(n_sequences, T, seed)``. With several
    inputs the gain's ``G`` starts at :func:`koopman_place.robust_gain_parameters`.

    Parameters
    ----------
    plant : systems.ControlSystem
    poles : array_like, shape (D,)
    seed : int, default 0
    n_sequences, T : int
        Identification data.
    hidden : int, default 8
        Width of the ReLU layer, at least ``2 D``.

    Returns
    -------
    KoopmanPolicy
        One policy (``P = 1``).
    """
    from .identification import fit_linear_model
    from .policies import KoopmanPolicy

    D = plant.n_outputs
    if hidden < 2 * D:
        raise ValueError(f"hidden must be at least 2 D = {2 * D}, got {hidden}")
    Y, U = plant.random_control_data(n_sequences, T, seed)
    A, B = fit_linear_model(Y, U)
    eye = np.eye(D)
    W1 = np.zeros((hidden, D))
    W1[:D], W1[D:2 * D] = eye, -eye
    W2 = np.zeros((D, hidden))
    W2[:, :D], W2[:, D:2 * D] = eye, -eye
    t = lambda a: torch.as_tensor(a, dtype=torch.float64).unsqueeze(0)
    psi = [(t(W1), t(np.zeros(hidden))), (t(W2), t(np.zeros(D)))]
    return KoopmanPolicy(psi, t(A), t(B), np.asarray(poles, dtype=complex))
