"""Van der Pol oscillator: place the closed-loop eigenvalues at 0.96 e^{+-0.2i}.
=============================================================================

A MATLAB-style session with koopman_place: plant, pole spec, design, check,
simulate, pzmap / rlocus / response plots. The target is the paper's
``|lambda| = 0.96, arg lambda = 0.2``.

Run (with koopman_place installed, or ``PYTHONPATH=.`` from the repository root)::

    python examples/vanderpol.py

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

# %% The plant: x1' = x2, x2' = (1 - x1^2) x2 - x1 + u, |u| <= 5, sampled at dt = 0.1 s.
plant = systems.vanderpol()
print(plant)

# %% Target poles from a spec: the paper's lambda = 0.96 e^{0.2i}, and what it means.
poles = poles_from_spec(magnitude=0.96, angle=0.2)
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
pzmap(data, grid=True).figure.savefig(out / "vanderpol_pzmap.png", dpi=110)
rlocus(ctrl).figure.savefig(out / "vanderpol_rlocus.png", dpi=110)
response_plot(ctrl, n_runs=3, seed=0).figure.savefig(out / "vanderpol_response.png", dpi=110)
print(f"figures saved in {out}")
if show:
    plt.show()
