"""Warnings a trained design earns (decisions D24, D28): no progress, little progress, a check
mismatch, training cut by its epoch cap."""

import warnings

import numpy as np
import pytest

import systems
from koopman_place import DesignOptions, design_pole_placement
from koopman_place.engine import TrainResult, evaluate_policies, run_rngs
from koopman_place.koopman import _training_flags

POLES = np.array([0.95 * np.exp(0.2j), 0.95 * np.exp(-0.2j)])
TINY = dict(max_epochs=6, eval_every=3, n_validation=3, batch_size=3, T=60, n_sequences=20,
            pretrain_epochs=3)


def _result(start, best, best_epoch, stop_epoch=5000, stop_reason="patience"):
    return TrainResult(params={}, best_validation_error=best, best_epoch=best_epoch,
                       stop_epoch=stop_epoch, stop_reason=stop_reason, n_skipped=0,
                       history={"validation_error": np.array([start, best])})


@pytest.mark.parametrize("start, best, best_epoch, check, stop, expected", [
    (0.02, 0.002, 3000, 0.003, "patience", []),                       # a factor 10, late: fine
    (0.02, 0.02, 0, 0.02, "patience", ["no_progress"]),
    (0.02, 0.015, 3000, 0.016, "patience", ["little_progress"]),      # less than 2x
    (0.02, 0.002, 40, 0.002, "patience", ["little_progress"]),        # all by the 2nd validation
    (0.02, 0.002, 40, 0.002, "max_epochs", []),                       # short training: not a stall
    (0.02, 0.002, 4500, 0.002, "max_epochs", ["not_converged"]),      # cap hit, best 500 epochs old
    (0.02, 0.002, 2900, 0.002, "max_epochs", []),                     # best older than the patience
    (0.02, 0.002, 3000, 0.0041, "patience", ["check_mismatch"]),      # fresh runs > 2x validation
    (0.02, 0.02, 0, 0.05, "patience", ["no_progress", "check_mismatch"]),
    (0.02, 0.02, 0, 0.05, "interrupted", []),
])
def test_flag_rules(start, best, best_epoch, check, stop, expected):
    opts = DesignOptions(eval_every=20, max_epochs=5000)
    flags = _training_flags(_result(start, best, best_epoch, stop_reason=stop), check, False, opts)
    assert [f for f, _ in flags] == expected
    # A probe that won is progress by itself; the ratio is an option.
    if expected[:1] == ["no_progress"]:
        assert "no_progress" not in [f for f, _ in _training_flags(
            _result(start, best, best_epoch), check, True, opts)]
    if expected == ["not_converged"]:
        # A restart's own cap (at most `patience` epochs) is not the design's budget.
        restart = _result(start, best, 1500, stop_epoch=2000, stop_reason="max_epochs")
        assert _training_flags(restart, check, False, opts) == []
    loose = _training_flags(_result(start, best, best_epoch, stop_reason=stop), check, False,
                            DesignOptions(eval_every=20, warn_ratio=1.2))
    if "little_progress" in expected and best_epoch > 100:
        assert "little_progress" not in [f for f, _ in loose]


def test_check_runs_are_their_own_stream_and_set_the_flag():
    plant = systems.vanderpol()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = design_pole_placement(plant, POLES, method="koopman", seed=2, check_runs=7, **TINY)
        off = design_pole_placement(plant, POLES, method="koopman", seed=2, check_runs=0, **TINY)
    ref = evaluate_policies(plant, c.policy, POLES, 7, run_rngs([2], "check")[0], T=60)
    assert c.info["check_error"] == pytest.approx(float(ref.mean()), rel=1e-12)
    assert "check_error" not in off.info
    assert off.info["best_validation_error"] == c.info["best_validation_error"]
    flags = c.info.get("flags", [])
    best = c.info["best_validation_error"]
    assert ("check_mismatch" in flags) == (c.info["check_error"] > 2 * best)
    assert c.info.get("flag") == (flags[0] if flags else None)
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    for f in flags:
        assert any("seed 2" in m for m in messages), f


def test_flag_options_are_checked():
    with pytest.raises(ValueError, match="check_runs"):
        DesignOptions(check_runs=-1)
    with pytest.raises(ValueError, match="warn_ratio"):
        DesignOptions(warn_ratio=1.0)
    with pytest.raises(TypeError, match="warn_ratio"):
        DesignOptions(warn_ratio="2")
