"""Scout environment: gymnasium contract, rewards against the sensor, vectorised twin."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aqr_field.training.scout_env import ScoutEnv, VecScoutEnv, cell_centres
from sim_backend.plantation import generate_plantation
from sim_backend.sensor import ScoutSensor


def test_import_aqr_field_registers_the_env_without_torch():
    import subprocess
    import sys

    code = ("import sys, gymnasium, aqr_field; env = gymnasium.make('aqr_field/Scout-v0'); "
            "env.reset(seed=0); print(env.action_space.n, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert out.split() == ["5", "False"]


def test_check_env_passes_on_the_registered_env():
    env = gym.make("aqr_field/Scout-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space == gym.spaces.Discrete(100)
    assert env.action_space == gym.spaces.Discrete(5)


def test_rewards_match_the_sensor_and_the_paper():
    p = generate_plantation(3)
    env = ScoutEnv()
    s, info = env.reset(seed=0, options={"plantation": p})
    centres = cell_centres(p.width_m, p.length_m, 10, 10)
    sensor = ScoutSensor(p)
    sensor.sense(*centres[0])  # the start cell is sensed on reset
    assert info["detected"] == sensor.n_detected and s == 0
    # off-grid: S and W from the corner cost -1 and leave the drone in place
    for a in (1, 3):
        s, r, term, trunc, _ = env.step(a)
        assert (s, r, term, trunc) == (0, -1.0, False, False)
    rng = np.random.default_rng(0)
    col = row = 0
    for _ in range(198):
        a = int(rng.integers(5))
        dc, dr = [(0, 1), (0, -1), (1, 0), (-1, 0), (0, 0)][a]
        s, r, term, trunc, info = env.step(a)
        if 0 <= col + dc < 10 and 0 <= row + dr < 10:
            col, row = col + dc, row + dr
            n_new = len(sensor.sense(*centres[row * 10 + col], inspect=a == 4))
            assert r == (n_new if n_new else -0.1)
        else:
            assert r == -1.0
        assert s == row * 10 + col and not term
    assert trunc, "the 200-step cap is a truncation"
    assert info["detected"] == sensor.n_detected
    assert info["detection_rate"] == sensor.n_detected / sensor.n_positive


def test_seeded_reset_reproduces_the_plantation():
    a, b = ScoutEnv(), ScoutEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    assert np.array_equal(a.plantation.stage, b.plantation.stage)


def test_vectorised_env_agrees_with_the_single_env():
    plantations = [generate_plantation(s) for s in range(6)]
    vec = VecScoutEnv(6)
    obs, _ = vec.reset(seed=0, options={"plantations": plantations})
    singles = [ScoutEnv() for _ in plantations]
    for env, p in zip(singles, plantations, strict=True):
        env.reset(options={"plantation": p})
    rng = np.random.default_rng(1)
    for _ in range(200):
        actions = rng.integers(5, size=6)
        obs, rew, term, trunc, info = vec.step(actions)
        for i, env in enumerate(singles):
            s, r, _, t, inf = env.step(actions[i])
            assert obs[i] == s and rew[i] == pytest.approx(r) and trunc[i] == t
            assert info["detected"][i] == inf["detected"]
    assert trunc.all()
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(actions)
