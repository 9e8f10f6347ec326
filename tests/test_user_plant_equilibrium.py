"""A user-defined plant whose equilibrium is not the origin: the textbook design and ours on it."""

import warnings

import casadi as ca
import numpy as np

import koopman_place as kp
import systems


def _offset_pendulum():
    # x1' = x2 + 0.3 cannot vanish at the origin, whatever u: the natural equilibrium is
    # x2 = -0.3, sin(x1) = 0.5 * 0.3 (decision D9 falls back to it).
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1] + 0.3, -ca.sin(x[0]) - 0.5 * x[1] + u)
    return systems.ControlSystem(states=x, inputs=u, rhs=rhs, state_bounds=(-10, 10),
                                 input_bounds=(-3, 3), initial_state=(-1.5, 1.5), dt=0.1,
                                 noise_std=1e-2, name="offset_pendulum")


def test_linearize_uses_the_natural_equilibrium_and_ours_is_no_worse_at_a_decaying_target():
    plant = _offset_pendulum()
    lam = 0.96 * np.exp(0.15j)
    poles = [lam, np.conj(lam)]
    lin = kp.design_pole_placement(plant, poles, method="linearize")
    assert lin.info["operating_point_rule"] == "natural"
    np.testing.assert_allclose(lin.info["x_e"], [np.arcsin(0.15), -0.3], atol=1e-9)
    np.testing.assert_allclose(lin.info["u_e"], [0.0], atol=1e-12)
    # The gain places the poles on the discretised linearisation.
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(lin.A - lin.B @ lin.F)),
                               np.sort_complex(poles), atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ours = kp.design_pole_placement(plant, poles, method="koopman", seed=0, n_sequences=40,
                                        pretrain_epochs=5, max_epochs=40, eval_every=20)
    seed = 10_000
    assert ours.evaluate(n_runs=50, seed=seed) <= lin.evaluate(n_runs=50, seed=seed)
