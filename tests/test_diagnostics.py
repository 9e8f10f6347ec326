"""Degenerate-run diagnostics on synthetic constant and saturated runs."""

import numpy as np
import pytest

import systems
from koopman_place.diagnostics import degenerate_runs


def _runs():
    plant = systems.vanderpol()                   # noise 1e-2, x in [-10, 10], u in [-5, 5]
    rng = np.random.default_rng(0)
    T = 200
    t = np.arange(T)
    X = np.zeros((4, T, 2))
    X[1] = np.stack([np.sin(0.3 * t), np.cos(0.3 * t)], -1)          # oscillating
    X[2, :, 0] = np.where(t < 100, np.sin(0.3 * t), 10.0)            # at the state bound
    X[2, :, 1] = np.cos(0.3 * t)
    X[3] = np.stack([np.sin(0.3 * t), np.cos(0.3 * t)], -1)
    X[0, :, 0] = np.exp(-0.2 * t)                                    # decays to a constant
    Y = X + plant.noise_std * rng.standard_normal(X.shape)
    U = np.zeros((4, T - 1, 1))
    U[3, 60:] = 7.0                                                  # beyond the input bound
    return plant, Y, U, X


def test_constant_and_saturated_runs():
    plant, Y, U, X = _runs()
    flags = degenerate_runs(plant, Y, U, X)
    np.testing.assert_array_equal(flags.constant, [True, False, False, False])
    np.testing.assert_array_equal(flags.saturated, [False, False, True, True])
    np.testing.assert_array_equal(flags.any, [True, False, True, True])
    # Without U or X the corresponding test is skipped.
    np.testing.assert_array_equal(degenerate_runs(plant, Y, X=X).saturated, [False, False, True, False])
    np.testing.assert_array_equal(degenerate_runs(plant, Y, U=U).saturated, [False, False, False, True])
    assert not degenerate_runs(plant, Y).saturated.any()


def test_thresholds_are_arguments():
    plant, Y, U, _ = _runs()
    # Saturated on 20 % of the last half: not by default, yes at a 10 % threshold.
    U2 = np.zeros_like(U)
    U2[:, -20:] = 5.0
    assert not degenerate_runs(plant, Y, U2).saturated.any()
    assert degenerate_runs(plant, Y, U2, saturated_fraction=0.1).saturated.all()
    # A sinusoid of amplitude 0.02 (std 0.014) is constant at 3 noise std, not at 1.
    t = np.arange(200)
    Z = np.stack([0.02 * np.sin(0.5 * t)] * 2, -1)[None]
    assert degenerate_runs(plant, Z).constant[0]
    assert not degenerate_runs(plant, Z, noise_factor=1.0).constant[0]
    # The tail decides: the decaying run is not constant over its whole length.
    assert not degenerate_runs(plant, Y[:1], tail=1.0).constant[0]


def test_bad_arguments():
    plant, Y, U, X = _runs()
    with pytest.raises(ValueError, match="Y must have 2 channels"):
        degenerate_runs(plant, Y[..., :1])
    with pytest.raises(ValueError, match="U must have shape"):
        degenerate_runs(plant, Y, U[:, 1:])
    with pytest.raises(ValueError, match="X must have shape"):
        degenerate_runs(plant, Y, X=X[:, :, :1])
    with pytest.raises(ValueError, match="tail"):
        degenerate_runs(plant, Y, tail=0)
    with pytest.raises(ValueError, match="saturated_fraction"):
        degenerate_runs(plant, Y, saturated_fraction=1.0)
