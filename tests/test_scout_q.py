"""Scout trainer: Eq. 1 by hand, the epsilon gate, replay, and learning in a short run."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from aqr_field.training.run import scout_episode
from aqr_field.training.scout_env import ScoutEnv
from aqr_field.training.scout_q import EpsilonGate, ScoutQLearner
from sim_backend.plantation import generate_plantation


def test_q_update_equals_eq1_on_a_hand_worked_transition():
    learner = ScoutQLearner(alpha=0.1, gamma=0.9)
    learner.q[12, 2] = 0.5
    learner.q[13] = [0.2, -0.3, 1.5, 0.0, 0.7]
    # Q[12,E] <- 0.5 + 0.1 * (3 + 0.9 * 1.5 - 0.5) = 0.5 + 0.1 * 3.85 = 0.885
    td = learner.update(12, 2, 3.0, 13)
    assert td == pytest.approx(3.85)
    assert learner.q[12, 2] == pytest.approx(0.885)
    assert np.count_nonzero(learner.q) == 1 + 4  # only Q[12, E] changed (row 13 untouched)


def test_epsilon_decays_on_improvement_only():
    gate = EpsilonGate(epsilon=1.0, decay=0.5, ema_episodes=1, patience=15)  # EMA = reward
    assert gate.update(1.0) and gate.epsilon == 0.5  # first EMA is an improvement
    assert gate.update(2.0) and gate.epsilon == 0.25
    for _ in range(14):  # worse or equal: stagnant, no decay
        assert not gate.update(2.0)
    assert gate.epsilon == 0.25
    assert gate.update(0.0) and gate.epsilon == 0.125  # 15th stagnant episode forces it
    assert not gate.update(1.0) and gate.stagnant == 1  # counter restarted


def test_epsilon_gate_uses_a_100_episode_ema():
    gate = EpsilonGate(ema_episodes=100)
    gate.update(0.0)
    gate.update(101.0)
    assert gate.ema == pytest.approx(2.0)  # weight 2 / (100 + 1)


def test_replay_runs_eq1_over_stored_transitions_at_episode_end():
    learner = ScoutQLearner(replay_batch=32)
    learner.observe(0, 4, 1.0, 0)
    before = learner.q[0, 4]
    learner.end_episode(1.0, np.random.default_rng(0))
    # 32 more Eq. 1 updates of the same transition: Q -> fixed point, monotonically
    assert learner.q[0, 4] > before and learner.q[0, 4] < 1.0 / (1 - 0.9)


def test_short_training_run_improves_detection():
    """Paper hyperparameters, 200 episodes, a field whose disease focus recurs far from home.

    (On fresh uniform fields a cell-only table barely beats its own random start: see
    SPEC and benchmarks/bench_scout_routes.py.)
    """
    factory = functools.partial(generate_plantation, foci=[(80.0, 55.0, 10.0)])
    env, rng = ScoutEnv(factory), np.random.default_rng(0)
    learner = ScoutQLearner()
    env.reset(seed=0)
    field_rng = np.random.default_rng(1)
    rates = []
    for _ in range(200):  # the trainer's own episode loop
        _, info = scout_episode(env, learner, factory(field_rng), rng)
        rates.append(info["detection_rate"])
    assert learner.epsilon < 0.9
    assert np.mean(rates[-20:]) > np.mean(rates[:20]) + 0.05, (rates[:20], rates[-20:])
