"""SN: Koopman-autoencoder identification, then pole placement on the latent model, fixed.

The autoencoder fit itself is in the core
(:func:`koopman_place.identification.identify_sn`), because the proposed
method is pretrained with it; a sweep fits once per seed for both.
"""

import time

from koopman_place.controller import PolePlacementController, model_from_policy
from koopman_place.koopman import decoder_of, koopman_policy_from_fits, sn_fits_for
from koopman_place.registry import MethodSpec, register_method

__all__ = ["design_sn", "METHOD"]


def design_sn(plant, jobs, options, *, cache):
    """SN controllers ``u = -F(A, B) psi(y)`` for each ``(poles, seed)`` job.

    ``F`` is Ackermann's gain for one input and, for ``J > 1`` inputs,
    :func:`koopman_place.place` with the well-conditioned ``G`` of
    :func:`koopman_place.robust_gain_parameters` (held fixed: SN does not train).

    Parameters
    ----------
    plant : systems.ControlSystem
    jobs : list of (poles, seed)
    options : koopman_place.DesignOptions
    cache : dict
        ``cache["sn_fits"]``: SN fits by seed, reused and filled.
    """
    t0 = time.perf_counter()
    sn_fits = sn_fits_for(plant, jobs, options, cache)
    t_sn = time.perf_counter() - t0
    policy = koopman_policy_from_fits(jobs, sn_fits, options)
    out = []
    for j, (target, seed) in enumerate(jobs):
        fit = sn_fits[seed]
        out.append(PolePlacementController(
            plant, "sn", target, policy.select(j), model=model_from_policy(policy, j),
            decoder=decoder_of(fit), history={k: v[0] for k, v in fit.history.items()},
            info={"seed": seed, "wall_time": t_sn / len(jobs),
                  "sn_best_epoch": int(fit.best_epoch[0]),
                  "sn_validation_loss": float(fit.validation_loss[0])},
            options=options))
    return out


METHOD = register_method(MethodSpec(
    "sn", design_sn,
    summary="Koopman-autoencoder identification, then pole placement on the latent model "
            "(Ackermann for one input), fixed"))
