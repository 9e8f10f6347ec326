"""A user-defined plant: a damped pendulum written with CasADi, placed at zeta = 0.5, wn = 2 rad/s.
================================================================================================

Any nonlinear system goes through the same session as the paper's four:
declare its states, input and right-hand side with CasADi symbols, give the
bounds, the initial-state box and the sample time, and design. The free
pendulum swings at about 3.1 rad/s with little damping (zeta = 0.03); the
target asks for a slower, well-damped response.

Run (with koopman_place installed, or ``PYTHONPATH=.`` from the repository root)::

    python examples/pendulum.py

Environment: ``KOOPMAN_PLACE_EXAMPLE_BUDGET`` (small | moderate | paper),
``KOOPMAN_PLACE_EXAMPLE_OUT`` and ``SHOW=1``; see ``examples/_session.py``.
"""

import casadi as ca
import matplotlib.pyplot as plt
import numpy as np

import koopman_place as kp
import systems
from koopman_place import pole_map, pzmap, response_plot, rlocus
from koopman_place import poles_from_spec, spec_from_poles

from _session import example_setup   # budget, output folder, SHOW (examples/_session.py)

budget, options, out, show = example_setup()

# %% The plant: theta'' = -(g / l) sin(theta) - c theta' + u, a torque |u| <= 5, dt = 0.1 s.
x = ca.SX.sym("x", 2)                  # angle theta [rad], angular velocity [rad/s]
u = ca.SX.sym("u", 1)
g_over_l, c = 9.81, 0.2
xdot = ca.vertcat(x[1], -g_over_l * ca.sin(x[0]) - c * x[1] + u)
plant = systems.ControlSystem(states=x, inputs=u, rhs=xdot,
                              state_bounds=((-2 * np.pi, -10.0), (2 * np.pi, 10.0)),
                              input_bounds=(-5.0, 5.0), initial_state=((-1.0, -1.0), (1.0, 1.0)),
                              dt=0.1, noise_std=1e-2, name="pendulum")
print(plant)

# %% Target poles from a spec: zeta = 0.5, wn = 2 rad/s (the free pendulum: 0.03 and 3.1).
poles = poles_from_spec(zeta=0.5, wn=2.0, dt=plant.dt)
print("target poles:", np.round(poles, 4))
print("spec:", spec_from_poles(poles, dt=plant.dt))
print("free pendulum, linearised at rest:",
      spec_from_poles(poles_from_spec(s_poles=np.roots([1, c, g_over_l]), dt=plant.dt), plant.dt))

# %% Design (the paper's method: SN-pretrained, then end-to-end policy gradient).
print(f"designing with the {budget!r} budget {options} ...")
ctrl = kp.design_pole_placement(plant, poles, method="koopman", seed=0, **options)
print(ctrl)

# %% Check the eigenvalues: target, designed eig(A - B F), measured on the nonlinear plant.
sys = ctrl.to_statespace()             # latent model (A, B, I, 0, dt), like MATLAB's ss
cl = ctrl.closed_loop()                # (A - B F, B, I, 0, dt)
data = pole_map(ctrl, n_runs=50, seed=123)
print("open loop eig(A)      :", np.round(sys.poles(), 4))
print("designed eig(A - B F) :", np.round(cl.poles(), 4))
print("measured mean (DMD)   :", np.round(data.measured_mean, 4))
print("measured spec         :", spec_from_poles(data.measured_mean, dt=plant.dt))
print(f"eigenvalue error (MAE, 50 runs): {ctrl.evaluate(n_runs=50, seed=123):.4f}")
sl = kp.design_pole_placement(plant, poles, method="sl", seed=0,
                              n_sequences=options.get("n_sequences", 100))
print(f"  for comparison, the linear least-squares design (SL): {sl.evaluate():.4f}")

# %% Simulate three closed-loop runs (like lsim, on the nonlinear plant).
Y, U, X = ctrl.simulate(n_runs=3, T=200, seed=0)
saturated = np.mean(np.isclose(np.abs(U), plant.input_bounds[1]))
print(f"simulated Y {Y.shape}, U {U.shape}; "
      f"control at its bound {100 * saturated:.0f}% of the time")

# %% Plots: pole map (pzmap), root locus of the latent loop (rlocus), responses.
pzmap(data, grid=True).figure.savefig(out / "pendulum_pzmap.png", dpi=110)
rlocus(ctrl).figure.savefig(out / "pendulum_rlocus.png", dpi=110)
response_plot(ctrl, n_runs=3, seed=0).figure.savefig(out / "pendulum_response.png", dpi=110)
print(f"figures saved in {out}")
if show:
    plt.show()
