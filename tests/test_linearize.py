"""Linearisation, operating points and the textbook design, against closed forms and python-control."""

import casadi as ca
import control
import numpy as np
import pytest
import torch
from scipy.linalg import expm

import systems
from baselines.linearize import linearization_design
from koopman_place._validation import complete_pole_set
from koopman_place.engine import closed_loop_runs


def _linear_plant(A_c, B_c, **kw):
    n, J = np.shape(B_c)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", J)
    return systems.ControlSystem(states=x, inputs=u, rhs=ca.mtimes(ca.DM(A_c), x) + ca.mtimes(ca.DM(B_c), u),
                                 **kw)


def _pendulum(offset, u_max=2.0):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.2 * x[1] + offset + u)
    return systems.ControlSystem(states=x, inputs=u, rhs=rhs, state_bounds=(-10, 10),
                                 input_bounds=(-u_max, u_max), initial_state=(-1, 1), name="pendulum")


def test_double_integrator_closed_form_zoh_and_gain():
    dt = 0.1
    plant = _linear_plant([[0, 1], [0, 0]], [[0], [1]], input_bounds=(-5, 5), initial_state=(-1, 1), dt=dt)
    A, B, A_c, B_c = plant.linearize([0.3, -0.2], [0.1], return_continuous=True)
    np.testing.assert_array_equal(A_c, [[0, 1], [0, 0]])
    np.testing.assert_array_equal(B_c, [[0], [1]])
    np.testing.assert_allclose(A, [[1, dt], [0, 1]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(B, [[dt ** 2 / 2], [dt]], rtol=0, atol=1e-15)
    poles = [0.9 + 0.1j, 0.9 - 0.1j]
    d = linearization_design(plant, poles)
    assert d.rule == "origin" and d.gain_method == "place"
    K_ref = control.place(np.array([[1, dt], [0, 1]]), np.array([[dt ** 2 / 2], [dt]]), poles)
    np.testing.assert_allclose(d.K, K_ref, rtol=1e-10)
    np.testing.assert_allclose(d.W, -K_ref, rtol=1e-10)
    np.testing.assert_allclose(d.b, [0.0], atol=1e-15)


def test_zoh_matches_python_control_sample_system():
    A_c = np.array([[0.0, 1.0], [-2.0, -0.5]])
    B_c = np.array([[0.0], [1.0]])
    plant = _linear_plant(A_c, B_c, dt=0.25)
    A, B = plant.linearize([0, 0], [0])
    sysd = control.sample_system(control.ss(A_c, B_c, np.eye(2), 0), 0.25, method="zoh")
    np.testing.assert_allclose(A, sysd.A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B, sysd.B, rtol=1e-12, atol=1e-14)
    A2, _ = plant.linearize([0, 0], [0], dt=0.5)
    np.testing.assert_allclose(A2, expm(A_c * 0.5), rtol=1e-12)
    np.testing.assert_allclose(A2, A @ A, rtol=1e-12)


def test_vanderpol_jacobians_are_analytic():
    plant = systems.vanderpol(a=1.5, b=0.7)
    x = np.array([0.4, -1.3])
    _, _, A_c, B_c = plant.linearize(x, [0.2], return_continuous=True)
    a, b = 1.5, 0.7
    np.testing.assert_allclose(A_c, [[0, 1], [-2 * a * x[0] * x[1] - b, a * (1 - x[0] ** 2)]], rtol=1e-14)
    np.testing.assert_array_equal(B_c, [[0], [1]])


def test_operating_points_of_paper_systems():
    for make in (systems.vanderpol, systems.duffing):
        op = make().operating_point()
        assert op.rule == "origin"
        np.testing.assert_array_equal(op.x, 0.0)
        np.testing.assert_array_equal(op.u, 0.0)
    # FitzHugh-Nagumo: x1' = I at the origin whatever u, so the natural
    # equilibrium: x2 = (x1 + a)/b, then -x1^3/3 - x1/4 - 0.075 = 0 (one real root).
    op = systems.fitzhugh_nagumo().operating_point()
    assert op.rule == "natural"
    roots = np.roots([-1 / 3, 0, 1 - 1 / 0.8, 0.8 - 0.7 / 0.8])
    x1 = roots[np.abs(roots.imag) < 1e-12].real
    assert x1.size == 1
    np.testing.assert_allclose(op.x, [x1[0], (x1[0] + 0.7) / 0.8], rtol=1e-12)
    with pytest.raises(ValueError, match="cannot be held"):
        systems.fitzhugh_nagumo().operating_point(rule="origin")
    # Rossler: x1 = a x3, x2 = -x3, a x3^2 - c x3 + b = 0; the smaller root is nearer the origin.
    a, b, c = 0.2, 0.2, 5.7
    x3 = (c - np.sqrt(c ** 2 - 4 * a * b)) / (2 * a)
    op = systems.rossler().operating_point()
    assert op.rule == "natural"
    np.testing.assert_allclose(op.x, [a * x3, -x3, x3], rtol=1e-10)


def test_offset_torque_pendulum_operating_points():
    # The origin is held by u_e = -offset when that is within the bound...
    op = _pendulum(0.5).operating_point()
    assert op.rule == "origin"
    np.testing.assert_allclose(op.u, [-0.5], rtol=1e-14)
    # ...otherwise the natural equilibrium sin x1 = offset / g nearest the origin.
    plant = _pendulum(3.0, u_max=2.0)
    op = plant.operating_point()
    assert op.rule == "natural"
    np.testing.assert_allclose(op.x, [np.arcsin(3.0 / 9.81), 0.0], atol=1e-12)
    d = linearization_design(plant, [0.9, 0.8])
    assert d.rule == "natural"
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(d.A - d.B @ d.K).real), [0.8, 0.9], rtol=1e-10)
    # Policy: u = u_e - K (y - x_e).
    y = np.array([0.1, -0.3])
    u = d.policy().mean(torch.from_numpy(y)[None, None]).detach().numpy().ravel()
    np.testing.assert_allclose(u, d.u_e - d.K @ (y - d.x_e), rtol=1e-12)


def test_equilibrium_newton_and_failure():
    plant = _pendulum(0.0)
    np.testing.assert_allclose(plant.equilibrium(x_guess=[3.0, 0.1]), [np.pi, 0.0], atol=1e-12)
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    none = systems.ControlSystem(states=x, inputs=u, rhs=x ** 2 + 1, input_bounds=(-1, 1),
                                 initial_state=(-1, 1), name="noeq")
    with pytest.raises(ValueError, match="no equilibrium"):
        none.equilibrium()
    with pytest.raises(ValueError, match="no operating point"):
        none.operating_point()
    with pytest.raises(ValueError, match="x_e must have shape"):
        plant.equilibrium(x_guess=[0, 0, 0])
    with pytest.raises(ValueError, match="rule"):
        plant.operating_point(rule="nearest")


def test_multi_input_plant_through_control_place():
    A_c = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -0.3]])
    B_c = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    plant = _linear_plant(A_c, B_c, input_bounds=(-5, 5), initial_state=(-1, 1))
    E = expm(np.block([[A_c, B_c], [np.zeros((2, 5))]]) * plant.dt)
    A_ref, B_ref = E[:3, :3], E[:3, 3:]
    poles = [0.9 + 0.1j, 0.9 - 0.1j]
    d = linearization_design(plant, poles)
    assert d.K.shape == (2, 3) and d.gain_method == "place"
    np.testing.assert_allclose(d.design_poles, complete_pole_set(poles, 3))
    np.testing.assert_allclose(d.K, control.place(A_ref, B_ref, d.design_poles), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(d.A - d.B @ d.K)),
                               np.sort_complex(d.design_poles), atol=1e-10)
    # A pole twice is within rank(B) = 2; three times is not.
    d2 = linearization_design(plant, [0.8, 0.8], extra_poles=[0.5])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(d2.A - d2.B @ d2.K).real), [0.5, 0.8, 0.8],
                               atol=1e-7)
    with pytest.raises(ValueError, match="rank"):
        linearization_design(plant, [0.8, 0.8], extra_poles=[0.8])


def test_repeated_poles_single_input_use_ackermann():
    plant = systems.vanderpol()
    d = linearization_design(plant, [1.0, 1.0])
    assert d.gain_method == "acker"
    np.testing.assert_allclose(np.linalg.eigvals(d.A - d.B @ d.K), [1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(d.K.ravel(), np.ravel(control.acker(d.A, d.B, [1.0, 1.0])), rtol=1e-8)


def test_rossler_gets_extra_pole():
    d = linearization_design(systems.rossler(), [0.9 + 0.2j, 0.9 - 0.2j])
    np.testing.assert_allclose(d.design_poles[-1], 0.5 * abs(0.9 + 0.2j))
    np.testing.assert_allclose(d.b, d.u_e + d.K @ d.x_e)


def test_compiled_closed_loop_matches_cvodes_rollout():
    plant = systems.fitzhugh_nagumo()
    d = linearization_design(plant, [0.8 + 0.1j, 0.8 - 0.1j])
    x0 = d.x_e + np.array([[0.3, -0.2], [-0.1, 0.4]])
    Y, _, _ = closed_loop_runs(plant, d.policy(), x0, 60, ey=np.zeros((2, 60, 2)))
    Y_ref, _, _ = plant.rollout(lambda y: d.u_e + (y - d.x_e) @ -d.K.T, x0, T=60, noise=False)
    np.testing.assert_allclose(Y, Y_ref, atol=1e-6)
    # The regulated state tends to the operating point.
    assert np.abs(Y[:, -1] - d.x_e).max() < 1e-4


def test_square_invertible_output_is_transformed_and_others_refused():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -x[0] - 0.1 * x[1] + u)
    kw = {"states": x, "inputs": u, "rhs": rhs, "input_bounds": (-5, 5), "initial_state": (-1, 1)}
    plant = systems.ControlSystem(output=ca.vertcat(x[0], x[0] + 2 * x[1]), **kw)
    d = linearization_design(plant, [0.9, 0.8])
    xs = np.array([0.3, -0.7])
    y = np.array([xs[0], xs[0] + 2 * xs[1]])
    np.testing.assert_allclose(d.W @ y + d.b, d.u_e - d.K @ (xs - d.x_e), atol=1e-14)
    with pytest.raises(ValueError, match="fewer measurements .1. than states .2.*cannot be recovered"):
        linearization_design(systems.ControlSystem(output=x[0] ** 2 + x[1], **kw), [0.9, 0.8])
    # dh/dx = [[1, 1], [2, 2]] at any x: singular.
    with pytest.raises(ValueError, match="condition .*cannot be recovered"):
        linearization_design(systems.ControlSystem(output=ca.vertcat(x[0] + x[1], 2 * (x[0] + x[1])),
                                                   **kw), [0.9, 0.8])


def test_redundant_output_recovers_the_state_by_least_squares():
    """More measurements than states (C of full column rank): x - x_e = C^+ (y - y_e), so on any
    consistent measurement the law is the state feedback u_e - K (x - x_e)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -x[0] - 0.1 * x[1] + u)
    kw = {"states": x, "inputs": u, "rhs": rhs, "input_bounds": (-5, 5), "initial_state": (-1, 1)}
    plant = systems.ControlSystem(output=ca.vertcat(x[0], x[1], x[0] + x[1]), **kw)
    d = linearization_design(plant, [0.9, 0.8])
    ref = linearization_design(systems.ControlSystem(**kw), [0.9, 0.8])
    np.testing.assert_allclose(d.K, ref.K, rtol=1e-12)
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(d.W, -ref.K @ np.linalg.pinv(C), atol=1e-14)
    for xs in (np.array([0.3, -0.7]), np.array([-1.2, 0.4])):
        np.testing.assert_allclose(d.W @ (C @ xs) + d.b, d.u_e - d.K @ (xs - d.x_e), atol=1e-14)


def test_bad_operating_points():
    plant = _pendulum(0.5)
    with pytest.raises(ValueError, match="x_e must have shape"):
        linearization_design(plant, [0.9, 0.8], operating_point=([0, 0, 0], [-0.5]))
    with pytest.raises(ValueError, match="u_e must have shape"):
        linearization_design(plant, [0.9, 0.8], operating_point=([0, 0], [-0.5, 0]))
    with pytest.raises(ValueError, match="outside the input bound"):
        linearization_design(_pendulum(3.0), [0.9, 0.8], operating_point=([0, 0], [-3.0]))
    with pytest.raises(ValueError, match="not an equilibrium"):
        linearization_design(plant, [0.9, 0.8], operating_point=([0, 0], [0.0]))
    with pytest.raises(TypeError, match="operating_point"):
        linearization_design(plant, [0.9, 0.8], operating_point=3.0)
    with pytest.raises(ValueError, match="at most 2 poles"):
        linearization_design(plant, [0.9, 0.8, 0.7])
    d = linearization_design(plant, [0.9, 0.8], operating_point=([0, 0], [-0.5]))
    assert d.rule == "given"


def test_complete_pole_set():
    np.testing.assert_allclose(complete_pole_set([0.6j, -0.6j], 3), [0.6j, -0.6j, 0.3])
    np.testing.assert_allclose(complete_pole_set([0.5, 0.4], 2), [0.5, 0.4])
    np.testing.assert_allclose(complete_pole_set([0.5], 3, extra_poles=[0.1j, -0.1j]), [0.1j, -0.1j, 0.5])
    with pytest.raises(ValueError, match="needs 3 poles"):
        complete_pole_set([0.5], 3, extra_poles=[0.1])
    with pytest.raises(ValueError, match="at most 1"):
        complete_pole_set([0.5, 0.4], 1)


def test_non_differentiable_operating_point_is_refused_clearly():
    """Two tanks in series (outflow ~ sqrt(level)): the origin holds with zero inflow, but the
    square root has no derivative there; a level the user gives linearises and places."""
    h, q = ca.SX.sym("h", 2), ca.SX.sym("q", 1)
    out1, out2 = 0.5 * ca.sqrt(ca.fmax(h[0], 0)), 0.4 * ca.sqrt(ca.fmax(h[1], 0))
    plant = systems.ControlSystem(states=h, inputs=q, rhs=ca.vertcat(q - out1, out1 - out2),
                                  state_bounds=([0, 0], [np.inf, np.inf]), input_bounds=(0, 2),
                                  initial_state=([0.5, 0.5], [1.5, 1.5]), name="tanks")
    with pytest.raises(ValueError, match="Jacobians of 'tanks' .* are not finite"):
        linearization_design(plant, [0.95, 0.9])
    # Inflow 0.5 holds h1 = 1 and h2 = (0.5 / 0.4)^2.
    d = linearization_design(plant, [0.95, 0.9], operating_point=([1.0, 1.5625], [0.5]))
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(d.A - d.B @ d.K).real), [0.9, 0.95],
                               atol=1e-10)
