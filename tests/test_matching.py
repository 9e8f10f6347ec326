"""One-to-one eigenvalue matching against scipy's linear_sum_assignment, and its use in the engine."""

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

import systems
from baselines.linearize import linearization_design
from koopman_place import engine
from koopman_place.dmd import eigenvalue_error
from koopman_place.engine import TrainConfig, evaluate_policies, train_policy_gradient


def _scipy_reference(t, e):
    out = []
    for ti, ei in zip(t, e):
        d = np.abs(ti[:, None] - ei[None, :])
        r, c = linear_sum_assignment(d)
        out.append(d[r, c].sum() / len(ti))
    return np.array(out)


def test_one_to_one_hand_cases():
    # Targets {1, 1}, estimates {1, 0}: nearest lets one estimate serve both.
    assert eigenvalue_error([1, 1], [1, 0]) == 0.0
    assert eigenvalue_error([1, 1], [1, 0], matching="one-to-one") == 0.5
    # A conjugate pair estimated in swapped order costs nothing either way.
    pair = [0.6 + 0.8j, 0.6 - 0.8j]
    assert eigenvalue_error(pair, pair[::-1], matching="one-to-one") == 0.0
    # More estimates than targets: the best distinct pair of them.
    np.testing.assert_allclose(eigenvalue_error([1, 1], [0.0, 1.0, 0.9], matching="one-to-one"), 0.05)
    # The default is the paper's nearest matching, numbers unchanged.
    np.testing.assert_allclose(eigenvalue_error(pair, [0.6 + 0.8j, 5.0]), 0.8)


@pytest.mark.parametrize("K,Kp", [(2, 2), (3, 3), (3, 5), (6, 6), (9, 9), (4, 10)])
def test_one_to_one_matches_linear_sum_assignment(K, Kp):
    rng = np.random.default_rng(K * 100 + Kp)
    N = 40
    t = rng.normal(size=(N, K)) + 1j * rng.normal(size=(N, K))
    e = rng.normal(size=(N, Kp)) + 1j * rng.normal(size=(N, Kp))
    got = eigenvalue_error(t, e, matching="one-to-one")
    np.testing.assert_allclose(got, _scipy_reference(t, e), rtol=1e-13, atol=1e-15)
    assert np.all(got >= eigenvalue_error(t, e) - 1e-15)
    got_t = eigenvalue_error(torch.from_numpy(t), torch.from_numpy(e), matching="one-to-one")
    assert isinstance(got_t, torch.Tensor)
    np.testing.assert_allclose(got_t.numpy(), got, rtol=1e-15)


def test_one_to_one_broadcasts_and_enumerates_in_chunks(monkeypatch):
    rng = np.random.default_rng(3)
    t = rng.normal(size=(3, 1, 4)) + 0j
    e = rng.normal(size=(5, 4)) + 1j * rng.normal(size=(5, 4))
    ref = _scipy_reference(np.broadcast_to(t, (3, 5, 4)).reshape(-1, 4),
                           np.broadcast_to(e, (3, 5, 4)).reshape(-1, 4)).reshape(3, 5)
    from koopman_place import dmd
    monkeypatch.setattr(dmd, "_CHUNK_ELEMENTS", 24 * 4 * 2)     # two runs per chunk
    np.testing.assert_allclose(eigenvalue_error(t, e, matching="one-to-one"), ref, rtol=1e-13)


def test_matching_is_validated():
    with pytest.raises(ValueError, match="matching"):
        eigenvalue_error([1, 1], [1, 0], matching="hungarian")
    with pytest.raises(ValueError, match="at least as many"):
        eigenvalue_error([1, 1], [1], matching="one-to-one")
    with pytest.raises(ValueError, match="matching"):
        TrainConfig(matching="one_to_one")


def test_engine_passes_matching():
    plant = systems.vanderpol()
    poles = np.array([[1.0, 1.0], [np.exp(0.2j), np.exp(-0.2j)]])
    designs = [linearization_design(plant, p) for p in poles]
    from koopman_place.policies import MLPPolicy
    policy = MLPPolicy([(torch.from_numpy(np.stack([d.W for d in designs])),
                         torch.from_numpy(np.stack([d.b for d in designs])))])
    near = evaluate_policies(plant, policy, poles, n_runs=5, seed=1, T=60)
    one = evaluate_policies(plant, policy, poles, n_runs=5, seed=1, T=60, matching="one-to-one")
    assert near.shape == one.shape == (2, 5)
    assert np.all(one >= near - 1e-15)
    with pytest.raises(ValueError, match="matching"):
        evaluate_policies(plant, policy, poles, n_runs=5, matching="best")


def test_training_reward_uses_config_matching(monkeypatch):
    seen = []
    real, real_fast = engine.eigenvalue_error, engine._eigenvalue_error_unchecked

    def spy(target, estimated, matching="nearest"):
        seen.append(matching)
        return real(target, estimated, matching=matching)

    def spy_fast(target, estimated, matching="nearest"):
        seen.append(matching)
        return real_fast(target, estimated, matching)
    monkeypatch.setattr(engine, "eigenvalue_error", spy)
    monkeypatch.setattr(engine, "_eigenvalue_error_unchecked", spy_fast)
    plant = systems.vanderpol()
    d = linearization_design(plant, [0.9, 0.8])
    policy = d.policy()
    config = TrainConfig(max_epochs=2, batch_size=2, T=20, eval_every=1, n_validation=2,
                         matching="one-to-one")
    train_policy_gradient(plant, policy, [0.9, 0.8], [0], config)
    assert seen and set(seen) == {"one-to-one"}
