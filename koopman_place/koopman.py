"""The proposed method: ``u = -acker(A, B, poles) psi(y)``, SN-pretrained, then end-to-end REINFORCE.

Iwata & Kawahara's learner. The Koopman autoencoder (SN) fit gives the
encoder ``psi`` and the latent model ``(A, B)``; the policy-gradient engine
then trains ``psi``, ``A`` and ``B`` together through the Ackermann layer so
that the eigenvalues Hankel DMD measures on the closed loop of the real
plant approach the targets.
"""

import time

import numpy as np
import torch

from .controller import PolePlacementController, model_from_policy
from .engine import train_policy_gradient
from .identification import identify_sn
from .policies import KoopmanPolicy
from .registry import MethodSpec, register_method

__all__ = ["design_koopman", "sn_fits_for", "koopman_policy_from_fits", "METHOD"]


def sn_fits_for(plant, jobs, options, cache):
    """The SN fit of every job's seed, fitted once per seed and kept in ``cache["sn_fits"]``."""
    sn_fits = cache.setdefault("sn_fits", {})
    K = len(jobs[0][0])
    missing = sorted({s for _, s in jobs if s not in sn_fits})
    if missing:
        fit = identify_sn(plant, missing, K, options)
        for j, s in enumerate(missing):
            sn_fits[s] = fit.select([j])
    for _, s in jobs:
        if sn_fits[s].A.shape[-1] != K:
            raise ValueError(f"the SN fit given for seed {s} has K = {sn_fits[s].A.shape[-1]}, "
                             f"but {K} poles were asked for")
    return sn_fits


def koopman_policy_from_fits(jobs, sn_fits, options):
    """A :class:`KoopmanPolicy` with one member per ``(poles, seed)`` job, from the SN fit of its seed."""
    fits = [sn_fits[seed] for _, seed in jobs]
    psi = [(torch.cat([f.psi_layers[i][0] for f in fits]), torch.cat([f.psi_layers[i][1] for f in fits]))
           for i in range(len(fits[0].psi_layers))]
    return KoopmanPolicy(psi, torch.cat([f.A for f in fits]), torch.cat([f.B for f in fits]),
                         np.stack([target for target, _ in jobs]), max_cond=options.max_cond)


def decoder_of(fit):
    """The SN decoder of a single fit as numpy layers ``[(W, b), ...]``."""
    return [(W[0].numpy().copy(), b[0].numpy().copy()) for W, b in fit.decoder_layers]


def design_koopman(plant, jobs, options, *, cache):
    """Controllers of the proposed method for each ``(poles, seed)`` job, trained as one batch.

    Parameters
    ----------
    plant : systems.ControlSystem
    jobs : list of (poles, seed)
    options : koopman_place.DesignOptions
    cache : dict
        Shared by the calls of one sweep; ``cache["sn_fits"]`` holds the SN
        fits by seed, so that SN and this method fit once per seed.

    Returns
    -------
    list of PolePlacementController
    """
    t0 = time.perf_counter()
    sn_fits = sn_fits_for(plant, jobs, options, cache)
    t_sn = time.perf_counter() - t0
    policy = koopman_policy_from_fits(jobs, sn_fits, options)
    seeds = [s for _, s in jobs]
    results = train_policy_gradient(plant, policy, policy.poles, seeds, options.train_config(),
                                    callback=options.callback)
    wall = time.perf_counter() - t0
    out = []
    for j, ((target, seed), res) in enumerate(zip(jobs, results)):
        fit = sn_fits[seed]
        out.append(PolePlacementController(
            plant, "koopman", target, policy.select(j), model=model_from_policy(policy, j),
            decoder=decoder_of(fit), history=res.history,
            info={"seed": seed, "wall_time": wall / len(jobs), "batch_wall_time": wall,
                  "sn_wall_time": t_sn, "stop_epoch": res.stop_epoch,
                  "stop_reason": res.stop_reason, "best_epoch": res.best_epoch,
                  "n_skipped": res.n_skipped, "best_validation_error": res.best_validation_error,
                  "sn_best_epoch": int(fit.best_epoch[0])},
            options=options))
    return out


METHOD = register_method(MethodSpec(
    "koopman", design_koopman, trains=True, single_input=True,
    summary="the paper's method: u = -acker(A, B, poles) psi(y), SN-pretrained, then "
            "end-to-end REINFORCE through the Ackermann layer"))
