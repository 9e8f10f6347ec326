"""Slow regression checks of the science: the end-to-end learner beats the two-step methods.

Run with ``python -m pytest -m slow``. A moderate budget (SN pretraining at the paper's
settings, up to 2,000 policy-gradient epochs) on the paper's Van der Pol row
``0.96 e^{0.2i}``; the full protocol is in RESULTS.md.
"""

import numpy as np
import pytest

import systems
from koopman_place import design_many

pytestmark = pytest.mark.slow

LAM = 0.96 * np.exp(0.2j)
POLES = [LAM, np.conj(LAM)]


def test_koopman_beats_sl_and_sn_on_van_der_pol():
    plant = systems.vanderpol()
    fits = {}
    jobs = [(POLES, 0)]
    sl, = design_many(plant, jobs, "sl")
    sn, = design_many(plant, jobs, "sn", sn_fits=fits)
    ours, = design_many(plant, jobs, "koopman", sn_fits=fits, max_epochs=2000, patience=1000)
    mae = {name: c.evaluate(n_runs=50, seed=10_000) for name, c in
           (("sl", sl), ("sn", sn), ("koopman", ours))}
    assert mae["koopman"] < min(mae["sl"], mae["sn"]), mae
    # The design itself is exact on the latent model.
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(ours.A - ours.B @ ours.F)),
                               np.sort_complex(POLES), atol=1e-10)
