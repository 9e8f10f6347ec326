"""SL: least-squares linear model ``y[t+1] = A y[t] + B u[t]``, then pole placement on it, fixed.

Ackermann's formula for one input, the Sylvester placement
(:func:`koopman_place.place_np`, a well-conditioned closed loop) for several.
"""

import time

import torch

from koopman_place._validation import complete_pole_set
from koopman_place.acker import acker_np
from koopman_place.controller import PolePlacementController
from koopman_place.identification import fit_linear_model, identification_data
from koopman_place.place import place_np
from koopman_place.policies import MLPPolicy
from koopman_place.registry import MethodSpec, register_method

__all__ = ["design_sl", "METHOD"]


def design_sl(plant, jobs, options, *, cache=None):
    """SL controllers ``u = -F y`` for each ``(poles, seed)`` job, ``F`` of shape ``(J, D)``.

    The model is fitted on the identification data of the job's seed
    (:func:`koopman_place.identification.identification_data`). On a
    D-dimensional measurement with K < D target poles, the placed set is the
    targets plus D - K extra poles (``options.extra_poles``; by default real
    poles at 0.5 max|lambda|, decision D6 of the README). The evaluation still
    compares the K Hankel DMD eigenvalues with the K targets.
    """
    t0 = time.perf_counter()
    D = plant.n_outputs
    designs = [complete_pole_set(target, D, options.extra_poles, label="method 'sl'")
               for target, _ in jobs]
    fits = {}
    for seed in sorted({s for _, s in jobs}):
        Y, U = identification_data(plant, [seed], options.n_sequences, options.T,
                                   integrator=options.data_integrator)
        fits[seed] = fit_linear_model(Y[0], U[0])
    out = []
    for (target, seed), design in zip(jobs, designs):
        A, B = fits[seed]
        if B.shape[1] == 1:
            F = acker_np(A, B, design, max_cond=options.max_cond)
        else:
            F = place_np(A, B, design, max_cond=options.max_cond)
        policy = MLPPolicy([(torch.from_numpy(-F)[None], torch.zeros(1, F.shape[0], dtype=torch.float64))])
        out.append(PolePlacementController(
            plant, "sl", target, policy,
            model={"A": A, "B": B, "F": F, "design_poles": design},
            info={"seed": seed, "wall_time": (time.perf_counter() - t0) / len(jobs)},
            options=options))
    return out


METHOD = register_method(MethodSpec(
    "sl", design_sl,
    summary="least-squares linear model y[t+1] = A y[t] + B u[t], then pole placement "
            "(Ackermann for one input), fixed"))
