"""Two coupled Van der Pol oscillators, two inputs: poles 0.96 e^{+-0.2i}, 0.9 e^{+-0.1i}.
=======================================================================================

The same MATLAB-style session on a plant with two actuators (one on each
oscillator's velocity). With several inputs a gain placing the poles is not
unique: every method places them with the Sylvester parametrisation
``koopman_place.place(A, B, poles, G)``, at a well-conditioned closed loop,
and the proposed method also learns ``G`` end to end with ``psi``, ``A`` and
``B``. The root locus scales the whole 2 x 2 loop by one gain ``k``.

Run (with koopman_place installed, or ``PYTHONPATH=.`` from the repository root)::

    python examples/coupled_oscillators.py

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

# %% The plant: two Van der Pol oscillators joined by a spring (c = 0.5), |u1|, |u2| <= 5, dt = 0.1 s.
plant = systems.coupled_oscillators()
print(plant)

# %% Four target poles: a fast pair 0.96 e^{0.2i} and a slower, better damped 0.9 e^{0.1i}.
poles = np.concatenate([poles_from_spec(magnitude=0.96, angle=0.2),
                        poles_from_spec(magnitude=0.9, angle=0.1)])
print("target poles:", np.round(poles, 4))
for pair in (poles[:2], poles[2:]):
    print("spec:", spec_from_poles(pair, dt=plant.dt))

# %% Design (the proposed method; the place() parameter G is trained with the rest).
print(f"designing with the {budget!r} budget {options} ...")
ctrl = kp.design_pole_placement(plant, poles, method="koopman", seed=0, **options)
print(ctrl)
print("gain F (2 x K):\n", np.round(ctrl.F, 3))

# %% Check the eigenvalues: target, designed eig(A - B F), measured on the nonlinear plant.
sys = ctrl.to_statespace()             # latent model (A, B, I, 0, dt), two inputs
cl = ctrl.closed_loop()                # (A - B F, B, I, 0, dt)
data = pole_map(ctrl, n_runs=50, seed=123)
print("open loop eig(A)      :", np.round(sys.poles(), 4))
print("designed eig(A - B F) :", np.round(cl.poles(), 4))
print("measured mean (DMD)   :", np.round(data.measured_mean, 4))
print(f"eigenvalue error (MAE, 50 runs): {ctrl.evaluate(n_runs=50, seed=123):.4f}")
sl = kp.design_pole_placement(plant, poles, method="sl", seed=0,
                              n_sequences=options.get("n_sequences", 100))
print(f"  for comparison, the linear least-squares design (SL): {sl.evaluate():.4f}")

# %% Simulate three closed-loop runs on the nonlinear plant.
Y, U, X = ctrl.simulate(n_runs=3, T=200, seed=0)
saturated = np.mean(np.isclose(np.abs(U), plant.input_bounds[1]), axis=(0, 1))
print(f"simulated Y {Y.shape}, U {U.shape}; control at its bound "
      f"{100 * saturated[0]:.0f}% (u1), {100 * saturated[1]:.0f}% (u2) of the time")

# %% Plots: pole map (pzmap), root locus of the 2 x 2 latent loop (rlocus), responses.
pzmap(data, grid=True).figure.savefig(out / "coupled_oscillators_pzmap.png", dpi=110)
rlocus(ctrl).figure.savefig(out / "coupled_oscillators_rlocus.png", dpi=110)
response_plot(ctrl, n_runs=3, seed=0).figure.savefig(out / "coupled_oscillators_response.png",
                                                     dpi=110)
print(f"figures saved in {out}")
if show:
    plt.show()
