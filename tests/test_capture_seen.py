"""``capture.state: seen``: the state's layout, the env's features, the net's size, a flight."""

from __future__ import annotations

import numpy as np
import pytest
from exec_support import always_capture_net, fly, inside_fence_and_landed, write_small_mission

from aqr_field.mission import load_mission
from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.capture_state import (
    POSITIVE_CAP,
    capture_state_of,
    state_dim,
    state_kind_of_dim,
    subcell_counts,
)
from aqr_field.policy.package import build_package, load_package
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.training.capture_env import CAPTURE, CaptureEnv, CaptureSettings
from aqr_field.training.config import TrainConfig
from aqr_field.training.run import train
from sim_backend.plantation import generate_plantation


def test_subcell_counts_bin_points_like_a_hand_count():
    # a 10 m x 6 m region from (20, 30), 5 x 3 subcells of 2 m x 2 m
    u = np.array([20.1, 21.9, 22.0, 29.99, 30.0, 25.0, 19.9])
    v = np.array([30.1, 31.0, 30.5, 35.9, 33.0, 33.0, 31.0])
    got = subcell_counts(u, v, (20.0, 30.0), (30.0, 36.0), 5, 3)
    want = np.zeros((3, 5), int)
    want[0, 0] = 2  # (20.1, 30.1), (21.9, 31.0)
    want[0, 1] = 1  # (22.0, 30.5)
    want[2, 4] = 1  # (29.99, 35.9); u = 30.0 and u = 19.9 lie outside
    want[1, 2] = 1  # (25.0, 33.0)
    assert got.tolist() == want.tolist()


def test_seen_layout_and_sizes():
    assert state_dim("paper") == 10 and state_dim("seen") == 60 and state_dim("seen", 3, 3) == 28
    assert state_kind_of_dim(60) == ("seen", 25) and state_kind_of_dim(11) is None
    paper = np.arange(10, dtype=np.float32) / 10
    counts = np.zeros((3, 3), int)
    counts[1, 2] = 1
    counts[2, 0] = 7
    s = capture_state_of("seen", paper, {(0, 0), (2, 1)}, counts)
    assert s.shape == (28,) and s.dtype == np.float32
    assert s[:10].tolist() == paper.tolist()
    framed, pos = s[10:19], s[19:]
    assert np.flatnonzero(framed).tolist() == [0, 1 * 3 + 2]  # row-major: (0,0), (col 2,row 1)
    assert pos[1 * 3 + 2] == pytest.approx(1 / POSITIVE_CAP) and pos[2 * 3 + 0] == 1.0
    assert capture_state_of("paper", paper, {(0, 0)}, counts) is paper


def test_env_seen_state_marks_frames_and_counts_the_scouts_positives():
    plantation = generate_plantation(5)
    values = np.zeros((100, 5))
    values[44] = 1.0  # top-1 region: cell (4, 4)
    table = ScoutQTable(values)
    pos = np.flatnonzero(plantation.positive)
    detected = np.column_stack([plantation.x_m[pos], plantation.y_m[pos]])
    env = CaptureEnv(CaptureSettings(state="seen", top_k=1))
    assert env.observation_space.shape == (60,)
    s, _ = env.reset(options={"plantation": plantation, "qtable": table, "detected": detected})
    # independent count: the region is cell (4, 4) of the 10 x 10 grid, cut 5 x 5
    cw, cl = plantation.width_m / 10, plantation.length_m / 10
    col = np.floor((detected[:, 0] - 4 * cw) / (cw / 5)).astype(int)
    row = np.floor((detected[:, 1] - 4 * cl) / (cl / 5)).astype(int)
    inside = (col >= 0) & (col < 5) & (row >= 0) & (row < 5)
    want = np.zeros((5, 5))
    np.add.at(want, (row[inside], col[inside]), 1)
    assert want.sum() > 0
    assert s[35:].tolist() == pytest.approx(np.minimum(want / POSITIVE_CAP, 1).ravel().tolist())
    assert not s[10:35].any()
    s, *_ = env.step(CAPTURE)  # at the centre subcell (2, 2)
    assert np.flatnonzero(s[10:35]).tolist() == [12]
    s, *_ = env.step(2)  # E: moving frames nothing
    s, *_ = env.step(CAPTURE)
    assert np.flatnonzero(s[10:35]).tolist() == [12, 13]


def test_seen_network_trains_packages_and_flies(tmp_path):
    result = train(TrainConfig(episodes=4, capture_state="seen", dqn_learning_starts=50,
                               field_rows=8, plants_per_row=16))
    net = CaptureNet.from_arrays(result.capture_arrays)
    assert net.state_dim == 60 and net.state_kind == "seen"
    assert net.n_parameters == 60 * 64 + 64 + 64 * 32 + 32 + 32 * 5 + 5
    # the package's manifest records the state and its size; loading checks it
    (tmp_path / "c.npz").write_bytes(net.to_npz_bytes())
    result.qtable.save(tmp_path / "q.json")
    pkg = build_package(tmp_path / "q.json", tmp_path / "c.npz", tmp_path / "p.aqrpkg")
    loaded = load_package(tmp_path / "p.aqrpkg")
    assert loaded.manifest["capture"]["input"]["state"] == "seen"
    assert loaded.manifest["capture"]["input"]["dim"] == 60
    assert len(loaded.manifest["capture"]["input"]["features"]) == 60
    assert loaded.manifest["capture"]["architecture"]["layers"] == [60, 64, 32, 5]
    assert pkg.capture.q_values(np.zeros(60)).shape == (5,)
    with pytest.raises(Exception, match=r"shape \(n, 60\)"):
        pkg.capture.q_values(np.zeros(10))

    # a seen network flies: the flight builds the 3 x 3 subgrid's 28-d state
    folder = tmp_path / "fly"
    mission = write_small_mission(folder, capture_steps=3)
    rng = np.random.default_rng(2)
    arrays = always_capture_net()
    arrays["fc1.weight"] = rng.normal(0, 0.1, (64, 28)).astype(np.float32)
    (folder / "c28.npz").write_bytes(CaptureNet.from_arrays(arrays).to_npz_bytes())
    build_package(folder / "q.json", folder / "c28.npz", folder / "policy.aqrpkg",
                  deployment_epsilon=0.0, overwrite=True)
    summary, fleet, _ = fly(mission, folder / "run")
    assert summary["capture_actions"] >= 1
    assert all(inside_fence_and_landed(fleet, load_mission(mission)).values())
