"""RL: model-free REINFORCE with a plain ReLU MLP policy D -> 8 -> 2 -> J."""

import time

import numpy as np

from koopman_place.controller import PolePlacementController
from koopman_place.engine import train_policy_gradient
from koopman_place.nn import mlp_init
from koopman_place.pathwise_train import PathwiseConfig, train_pathwise
from koopman_place.policies import MLPPolicy
from koopman_place.registry import MethodSpec, register_method

__all__ = ["design_rl", "design_rl_pathwise", "METHOD", "PATHWISE"]


def design_rl(plant, jobs, options, *, cache=None):
    """RL controllers for each ``(poles, seed)`` job, trained as one batch.

    Same engine, reward, exploration and early stopping as the proposed
    method; the policy is the paper's four-layered network
    ``D -> rl_hidden... -> J`` (default hidden widths (8, 2)), initialised
    from the job's seed.
    """
    t0 = time.perf_counter()
    sizes = (plant.n_outputs,) + tuple(options.rl_hidden) + (plant.n_inputs,)
    seeds = [s for _, s in jobs]
    policy = MLPPolicy(mlp_init(sizes, seeds))
    targets = [p for p, _ in jobs]
    results = train_policy_gradient(plant, policy, targets, seeds, options.train_config(),
                                    callback=options.callback)
    wall = time.perf_counter() - t0
    out = []
    for j, ((target, seed), res) in enumerate(zip(jobs, results)):
        out.append(PolePlacementController(
            plant, "rl", target, policy.select(j), history=res.history,
            info={"seed": seed, "wall_time": wall / len(jobs), "batch_wall_time": wall,
                  "stop_epoch": res.stop_epoch, "stop_reason": res.stop_reason,
                  "best_epoch": res.best_epoch, "n_skipped": res.n_skipped,
                  "best_validation_error": res.best_validation_error},
            options=options))
    return out


def design_rl_pathwise(plant, jobs, options, *, cache=None):
    """The RL policy trained by exact gradients through the plant model (model-based RL).

    Same network and initialisation as :func:`design_rl`, trained by
    :func:`koopman_place.pathwise_train.train_pathwise` (the Hankel DMD
    eigenvalue error of deterministic noisy runs, differentiated through the
    compiled simulator) instead of REINFORCE. Needs the plant's equations.
    """
    t0 = time.perf_counter()
    sizes = (plant.n_outputs,) + tuple(options.rl_hidden) + (plant.n_inputs,)
    seeds = [s for _, s in jobs]
    policy = MLPPolicy(mlp_init(sizes, seeds))
    targets = np.stack([p for p, _ in jobs])
    config = PathwiseConfig(max_steps=options.pathwise_steps, batch_size=options.batch_size,
                            lr=options.pathwise_lr, T=options.T, delay=options.delay,
                            eval_every=options.pathwise_eval_every,
                            patience=options.pathwise_patience, n_validation=options.n_validation,
                            matching=options.matching, dmd=options.dmd_kernel)
    results = train_pathwise(plant, policy, targets, seeds, config, callback=options.callback)
    wall = time.perf_counter() - t0
    return [PolePlacementController(
        plant, "rl-pathwise", target, policy.select(j), history=res.history,
        info={"seed": seed, "wall_time": wall / len(jobs), "batch_wall_time": wall,
              "stop_epoch": res.stop_epoch, "stop_reason": res.stop_reason,
              "best_epoch": res.best_epoch, "n_skipped": res.n_skipped,
              "best_validation_error": res.best_validation_error, "gradient": "pathwise"},
        options=options) for j, ((target, seed), res) in enumerate(zip(jobs, results))]


METHOD = register_method(MethodSpec(
    "rl", design_rl, trains=True,
    summary="model-free REINFORCE with a plain ReLU MLP policy D -> 8 -> 2 -> J"))

PATHWISE = register_method(MethodSpec(
    "rl-pathwise", design_rl_pathwise, trains=True, needs_model=True,
    summary="the RL policy trained by exact gradients through the plant model; needs the equations"))
