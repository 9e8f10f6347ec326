"""SN: Koopman-autoencoder identification, then Ackermann on the latent model, fixed.

The autoencoder fit itself is in the core (:func:`koopman_place.identify_sn`),
because the proposed method is pretrained with it.
"""

from koopman_place.design import PolePlacementController, _model_of

__all__ = ["wrap_sn"]


def wrap_sn(plant, jobs, policy, sn_fits, options, sn_wall_time):
    """SN controllers ``u = -acker(A, B, poles) psi(y)`` from the fitted autoencoders.

    Parameters
    ----------
    plant : systems.ControlSystem
    jobs : list of (poles, seed)
    policy : koopman_place.policies.KoopmanPolicy
        One member per job, built from the fit of the job's seed.
    sn_fits : dict
        ``seed -> AutoencoderFit``.
    options : koopman_place.design.DesignOptions
    sn_wall_time : float
        Time spent fitting, shared among the jobs.
    """
    out = []
    for j, (target, seed) in enumerate(jobs):
        fit = sn_fits[seed]
        out.append(PolePlacementController(
            plant, "sn", target, policy.select(j), model=_model_of(policy, j),
            decoder=[(W[0].numpy().copy(), b[0].numpy().copy()) for W, b in fit.decoder_layers],
            history={k: v[0] for k, v in fit.history.items()},
            info={"seed": seed, "wall_time": sn_wall_time / len(jobs),
                  "sn_best_epoch": int(fit.best_epoch[0]),
                  "sn_validation_loss": float(fit.validation_loss[0])},
            options=options))
    return out
