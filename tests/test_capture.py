"""Capture env, DQN targets, ICM reward, export to the numpy net, and the capture state."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from aqr_field.field.aqr import aqr_score, frame_aqr
from aqr_field.field.camera import Camera, project_plants
from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.capture_state import capture_state, capture_state_at
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.training.capture_dqn import CaptureDQN
from aqr_field.training.capture_env import CAPTURE, CaptureEnv, CaptureSettings
from aqr_field.training.icm import Curiosity
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import generate_plantation


def _table_over(col0: int, row0: int) -> ScoutQTable:
    """A table whose top-5 cells are a plus around (col0, row0)."""
    v = np.zeros((100, 5))
    for dc, dr in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
        v[(row0 + dr) * 10 + col0 + dc, 0] = 1.0
    return ScoutQTable(v)


def test_check_env_passes():
    check_env(CaptureEnv(CaptureSettings(orbit=False)), skip_render_check=True)


def test_capture_pays_eq4_of_the_best_new_positive_once():
    p = generate_plantation(2)
    env = CaptureEnv(CaptureSettings())
    s, _ = env.reset(seed=0, options={"plantation": p, "qtable": _table_over(4, 5)})
    assert env.region.col_min == 3 and env.region.row_max == 6
    # find a subcell whose nadir frame holds a positive, independently of the env's culling
    cam = Camera()
    for a in [2, 2, 0, 0, 3, 3, 3, 3, 1, 1, 1, 1, 2, 2, 2, 2]:
        u, v = env.position_m()
        boxes = project_plants(cam, CameraPoseStamp(u, v, 4.0, 0.0, -90.0), p)
        if any(b.positive for b in boxes):
            break
        env.step(a)
    else:
        pytest.fail("no positive under any visited subcell")
    expected = max(aqr_score(b.cx, b.cy, b.w, b.h) for b in boxes if b.positive)
    _, r, _, _, info = env.step(CAPTURE)
    assert r == pytest.approx(expected)
    assert info["capture_aqr"][-1] == pytest.approx(frame_aqr(boxes))
    n_new = len({b.plant_id for b in boxes if b.positive})
    assert info["orbits"] == n_new  # one orbit per newly framed positive plant
    _, r2, _, _, info2 = env.step(CAPTURE)  # same frame again: nothing new, no new orbit
    assert r2 == env.settings.reward_miss and info2["orbits"] == n_new
    assert info2["capture_aqr"][-1] == pytest.approx(frame_aqr(boxes))


def test_without_aqr_a_positive_capture_pays_plus_one():
    p = generate_plantation(2)
    env = CaptureEnv(CaptureSettings(aqr=False, orbit=False))
    env.reset(seed=0, options={"plantation": p, "qtable": _table_over(4, 5)})
    rewards = {env.step(a)[1] for a in [CAPTURE, 2, CAPTURE, 0, CAPTURE, 3, 3, CAPTURE]}
    assert rewards <= {1.0, -0.1, -0.05} and 1.0 in rewards


def test_unrendered_orbit_frames_all_hold_the_positive():
    """The training shortcut (count planned orbit frames) agrees with rendering them."""
    p = generate_plantation(4)
    infos = {}
    for render in (False, True):
        env = CaptureEnv(CaptureSettings(orbit_render=render))
        env.reset(seed=0, options={"plantation": p, "qtable": _table_over(5, 5)})
        for a in [CAPTURE, 2, CAPTURE, 0, CAPTURE, 3, CAPTURE, 3, CAPTURE, 1, CAPTURE]:
            *_, infos[render] = env.step(a)
    assert infos[True]["orbit_frames"] == infos[False]["orbit_frames"] > 0
    assert infos[True]["dataset_yield"] == infos[False]["dataset_yield"]
    assert min(infos[True]["orbit_aqr"]) > 1.0  # every orbit frame frames a positive


def test_moves_and_offgrid():
    env = CaptureEnv(CaptureSettings(orbit=False))
    env.reset(seed=1)
    assert (env.sub_col, env.sub_row) == (2, 2)
    env.step(0)
    env.step(0)
    obs, r, term, trunc, _ = env.step(0)  # third N from the centre leaves the 5x5 grid
    assert r == -1.0 and (env.sub_col, env.sub_row) == (2, 4) and obs[1] == 1.0
    for _ in range(47):  # 3 steps so far, 50 in all
        _, _, term, trunc, _ = env.step(1)
    assert trunc and not term


def _dqn(double: bool) -> CaptureDQN:
    torch.manual_seed(0)
    return CaptureDQN(double_dqn=double, learning_starts=0)


@pytest.mark.parametrize("double", [True, False])
def test_dqn_targets(double):
    dqn = _dqn(double)
    with torch.no_grad():  # make target and online disagree
        for p in dqn.target.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    s2 = torch.rand(64, 10)
    r = torch.rand(64)
    q_on, q_tg = dqn.online(s2).detach(), dqn.target(s2).detach()
    y = dqn.targets(r, s2, q_on)
    if double:  # online argmax, target evaluation
        expected = r + 0.9 * q_tg[torch.arange(64), q_on.argmax(1)]
    else:  # Eq. 3: max over the target network
        expected = r + 0.9 * q_tg.max(1).values
    assert torch.allclose(y, expected)
    assert not torch.allclose(
        dqn.targets(r, s2, q_on), (r + 0.9 * q_tg.max(1).values) if double else
        (r + 0.9 * q_tg[torch.arange(64), q_on.argmax(1)])
    )


def test_icm_reward_is_forward_model_mse_and_fades_with_learning():
    torch.manual_seed(0)
    icm = Curiosity()
    rng = np.random.default_rng(0)
    s, s2 = rng.random((8, 10), dtype=np.float32), rng.random((8, 10), dtype=np.float32)
    a = rng.integers(0, 5, 8)
    with torch.no_grad():
        x = torch.cat([torch.from_numpy(s), torch.eye(5)[torch.from_numpy(a)]], dim=1)
        manual = ((icm.model(x) - torch.from_numpy(s2)) ** 2).mean(1).numpy()
    assert np.allclose(icm.rewards(s, a, s2), manual, atol=1e-6)
    for _ in range(200):
        icm.learn(s, a, s2)
    assert icm.rewards(s, a, s2).mean() < 0.2 * manual.mean()


def test_exported_arrays_fly_as_the_numpy_net():
    dqn = _dqn(True)
    rng = np.random.default_rng(1)
    s = rng.random((50, 10), dtype=np.float32)
    dqn.end_episode(s, rng.integers(0, 5, 50), rng.random(50), s[::-1].copy())
    net = CaptureNet.from_arrays(dqn.arrays())
    states = rng.random((200, 10), dtype=np.float32)
    with torch.no_grad():
        ref = dqn.online(torch.from_numpy(states)).numpy()
    assert np.allclose(net.q_values(states), ref, atol=1e-5)
    assert all(v.dtype == np.float32 for v in dqn.arrays().values())
    assert dqn.arrays()["fc1.weight"].shape == (64, 10)  # torch (out, in)


def test_capture_state_layout_and_normalisation():
    q4 = np.array([0.1, 0.2, 0.3, 0.4])
    x = capture_state_at(4, 0, 9, 3, q4, 25, eps=0.05)
    assert x.dtype == np.float32 and x.shape == (10,)
    assert np.allclose(x, [1.0, 0.0, 1.0, 1 / 3, 0.1, 0.2, 0.3, 0.4, 0.5, 0.05])
    with pytest.raises(ValueError, match="4 values"):
        capture_state(0, 0, 0, 0, [1, 2, 3], 0, 0)
    with pytest.raises(ValueError, match="non-finite"):
        capture_state(np.nan, 0, 0, 0, q4, 0, 0)


def test_spiral_baseline_photographs_every_subcell_once():
    from aqr_field.training.baselines import capture_spiral

    env = CaptureEnv(CaptureSettings(orbit=False))
    env.reset(seed=3)
    spots = []
    for a in capture_spiral(5):
        if a == CAPTURE:
            spots.append((env.sub_col, env.sub_row))
        _, r, *_ = env.step(a)
        assert r != -1.0  # never leaves the subgrid
    assert len(spots) == 25 == len(set(spots)) and env.steps == 49


def test_per_transition_updates_act_with_the_network_just_updated():
    """The paper's online loop: each transition is stored (r_ex + beta r_in, r_in from the
    forward model before it learns) and the acting snapshot moves after one step."""
    torch.manual_seed(0)
    icm = Curiosity()
    dqn = CaptureDQN(learning_starts=0, batch=1, curiosity=icm, beta=0.1)
    rng = np.random.default_rng(2)
    s, s2 = rng.random(10, dtype=np.float32), rng.random(10, dtype=np.float32)
    before = dqn.policy().q_values(s[None])
    expected_r_in = float(icm.rewards(s[None], np.array([CAPTURE]), s2[None])[0])
    r_in = dqn.observe(s, CAPTURE, 2.5, s2)
    assert r_in == pytest.approx(expected_r_in)
    assert dqn.size == 1 and dqn._r[0] == pytest.approx(2.5 + 0.1 * expected_r_in)
    after = dqn.policy().q_values(s[None])
    assert not np.allclose(before, after)
    with torch.no_grad():
        ref = dqn.online(torch.from_numpy(s[None])).numpy()
    assert np.allclose(after, ref, atol=1e-5)  # acting uses the updated online network
    assert icm.rewards(s[None], np.array([CAPTURE]), s2[None])[0] < expected_r_in


def test_training_loop_learns_per_transition_when_asked():
    from aqr_field.training.config import TrainConfig
    from aqr_field.training.run import train

    cfg = TrainConfig(episodes=3, seed=4, dqn_update="transition", dqn_learning_starts=20,
                      checkpoint_every=100)
    online, episodic = train(cfg), train(cfg.with_overrides(dqn_update="episode"))
    assert all(r.mean_intrinsic > 0 for r in online.records)
    # same fields and exploration draws until the first update, then the policies part
    w_on, w_ep = online.capture_arrays["fc3.weight"], episodic.capture_arrays["fc3.weight"]
    assert w_on.shape == (5, 32) and not np.allclose(w_on, w_ep)
