"""Duffing oscillator: place the closed-loop eigenvalues from a settling time and an overshoot.
============================================================================================

A MATLAB-style session with koopman_place: plant, pole spec, design, check,
simulate, pzmap / rlocus / response plots. The target is a 10 s settling
time (2 % criterion) with 30 % overshoot: zeta = 0.36, wn = 1.09 rad/s,
i.e. ``|z|`` = 0.962, arg z = 0.102 rad at dt = 0.1 s.

Run (with koopman_place installed, or ``PYTHONPATH=.`` from the repository root)::

    python examples/duffing.py

Environment: ``KOOPMAN_PLACE_EXAMPLE_BUDGET`` (small | moderate | paper),
``KOOPMAN_PLACE_EXAMPLE_OUT`` and ``SHOW=1``; see ``examples/_session.py``.
"""

import matplotlib.pyplot as plt
import numpy as np

import koopman_place as kp
import systems
from koopman_place import pole_map, pzmap, response_plot, rlocus
from koopman_place import poles_from_spec, spec_from_poles

from _session import example_setup   # budget, output folder, SHOW (examples/_session.py)

budget, options, out, show = example_setup()

# %% The plant: x1' = x2, x2' = b x1 - a x1^3 - c x2 + u (a double well), |u| <= 10, dt = 0.1 s.
plant = systems.duffing()
print(plant)

# %% Target poles from a time-domain spec: 2% settling in 10 s with 30% overshoot.
poles = poles_from_spec(settling_time=10.0, overshoot=30.0, dt=plant.dt)
print("target poles:", np.round(poles, 4))
print("spec:", spec_from_poles(poles, dt=plant.dt))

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
pzmap(data, grid=True).figure.savefig(out / "duffing_pzmap.png", dpi=110)
rlocus(ctrl).figure.savefig(out / "duffing_rlocus.png", dpi=110)
response_plot(ctrl, n_runs=3, seed=0).figure.savefig(out / "duffing_response.png", dpi=110)
print(f"figures saved in {out}")
if show:
    plt.show()
