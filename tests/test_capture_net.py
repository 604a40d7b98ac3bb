"""numpy capture-network inference against the torch network it was exported from."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest
import torch

from aqr_field.errors import PolicyError
from aqr_field.policy.capture_net import CaptureNet


def _torch_net(seed: int) -> torch.nn.Sequential:
    torch.manual_seed(seed)
    return torch.nn.Sequential(
        torch.nn.Linear(10, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, 32),
        torch.nn.ReLU(),
        torch.nn.Linear(32, 5),
    )


def _export(net: torch.nn.Sequential) -> dict[str, np.ndarray]:
    """The layout ``aqr-fly train`` writes: fc1..fc3, torch (out, in), float32."""
    sd = net.state_dict()
    return {
        f"fc{i + 1}.{p}": sd[f"{idx}.{p}"].detach().numpy().astype(np.float32)
        for i, idx in enumerate((0, 2, 4))
        for p in ("weight", "bias")
    }


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@pytest.mark.parametrize("seed", [0, 1])
def test_numpy_matches_torch_on_10000_random_states(tmp_path, seed):
    net = _torch_net(seed)
    path = tmp_path / "capture.npz"
    path.write_bytes(_npz_bytes(_export(net)))
    capture = CaptureNet.from_npz(path)

    rng = np.random.default_rng(seed)
    states = rng.random((10_000, 10)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(states)).numpy().astype(np.float64)
    got = capture.q_values(states)

    assert got.shape == (10_000, 5)
    assert np.max(np.abs(got - expected)) < 1e-6
    # greedy actions agree wherever the top two Q-values are not a near tie
    top2 = np.sort(expected, axis=1)[:, -2:]
    clear = (top2[:, 1] - top2[:, 0]) > 1e-5
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(got.argmax(1)[clear], expected.argmax(1)[clear])
    # a single state gives the same row as the batch
    np.testing.assert_allclose(capture.q_values(states[7]), got[7], rtol=0, atol=1e-12)


def test_parameter_count_and_architecture():
    capture = CaptureNet.from_arrays(_export(_torch_net(0)))
    torch_count = sum(p.numel() for p in _torch_net(0).parameters())
    assert capture.n_parameters == torch_count == 10 * 64 + 64 + 64 * 32 + 32 + 32 * 5 + 5
    arch = capture.architecture()
    assert arch["layers"] == [10, 64, 32, 5]
    assert arch["parameters"] == torch_count


def test_round_trip_through_npz_bytes_is_exact():
    arrays = _export(_torch_net(3))
    capture = CaptureNet.from_npz_bytes(_npz_bytes(arrays))
    again = CaptureNet.from_npz_bytes(capture.to_npz_bytes())
    for key, value in arrays.items():
        np.testing.assert_array_equal(again.to_arrays()[key], value)


def test_act_uses_the_deployment_epsilon():
    arrays = _export(_torch_net(4))
    state = np.full(10, 0.5)
    greedy = CaptureNet.from_arrays(arrays, epsilon=0.0)
    best = greedy.greedy_action(state)
    rng = np.random.default_rng(0)
    assert {greedy.act(state, rng) for _ in range(200)} == {best}

    noisy = CaptureNet.from_arrays(arrays, epsilon=0.3)
    rng = np.random.default_rng(1)
    actions = np.array([noisy.act(state, rng) for _ in range(20_000)])
    # P(non-greedy) = eps * 4/5 = 0.24; binomial sd ~0.003
    assert abs(np.mean(actions != best) - 0.24) < 0.015
    assert set(actions.tolist()) == {0, 1, 2, 3, 4}


def test_masked_actions_are_never_taken_greedy_or_exploring():
    arrays = _export(_torch_net(4))
    state = np.full(10, 0.5)
    net = CaptureNet.from_arrays(arrays, epsilon=0.3)
    q = net.q_values(state)
    allowed = np.ones(5, dtype=bool)
    allowed[int(np.argmax(q))] = False  # the greedy choice is masked: the runner-up wins
    runner_up = int(np.argsort(q)[-2])
    assert net.greedy_action(state, allowed) == runner_up
    rng = np.random.default_rng(2)
    taken = {net.act(state, rng, allowed) for _ in range(2_000)}
    assert taken == set(np.flatnonzero(allowed).tolist())
    with pytest.raises(ValueError, match="at least one True"):
        net.act(state, rng, np.zeros(5, dtype=bool))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda a: a.update({"fc2.weight": a["fc2.weight"][:, :10]}), "fc2.weight has shape"),
        (lambda a: a["fc3.bias"].__setitem__(2, np.nan), "fc3.bias holds non-finite"),
        (lambda a: a["fc1.weight"].__setitem__((0, 0), np.inf), "fc1.weight holds non-finite"),
        (lambda a: a.pop("fc3.bias"), "missing array(s) fc3.bias"),
        (lambda a: a.update({"fc4.weight": np.zeros((5, 5), np.float32)}), "unexpected array"),
        (lambda a: a.update({"fc1.bias": np.array(["x"] * 64)}), "fc1.bias has dtype"),
    ],
)
def test_malformed_weights_are_refused_with_one_line(mutate, message):
    arrays = _export(_torch_net(0))
    mutate(arrays)
    with pytest.raises(PolicyError) as err:
        CaptureNet.from_npz_bytes(_npz_bytes(arrays))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_object_arrays_are_never_unpickled(tmp_path):
    arrays = {k: v for k, v in _export(_torch_net(0)).items()}
    arrays["fc1.bias"] = np.array([{"payload": 1}] * 64, dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with pytest.raises(PolicyError, match="pickled"):
        CaptureNet.from_npz_bytes(buf.getvalue())


def test_not_an_npz_is_refused(tmp_path):
    path = tmp_path / "capture.npz"
    path.write_bytes(b"\x80\x04this is a pickle stream, not an npz")
    with pytest.raises(PolicyError, match="a pickle stream; refusing"):
        CaptureNet.from_npz(path)
    path.write_bytes(b"hello")
    with pytest.raises(PolicyError, match="not an npz"):
        CaptureNet.from_npz(path)
    path.write_bytes(_npz_bytes(_export(_torch_net(0)))[:300])  # truncated archive
    with pytest.raises(PolicyError, match="truncated"):
        CaptureNet.from_npz(path)
    with pytest.raises(PolicyError, match="cannot read"):
        CaptureNet.from_npz(tmp_path / "missing.npz")


def test_bad_state_shape_and_epsilon_are_refused():
    arrays = _export(_torch_net(0))
    with pytest.raises(PolicyError, match="epsilon"):
        CaptureNet.from_arrays(arrays, epsilon=1.5)
    with pytest.raises(PolicyError, match=r"shape \(n, 10\)"):
        CaptureNet.from_arrays(arrays).q_values(np.zeros((3, 9)))


def test_flight_module_does_not_import_torch():
    import subprocess

    code = (
        "import sys, aqr_field.policy.capture_net; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def test_lying_npy_header_and_oversized_arrays_are_refused():
    import zipfile

    arrays = _export(_torch_net(0))
    good = _npy(arrays["fc1.bias"])
    # the header claims a billion floats while the member holds 64
    lying = good.replace(b"(64,), }        ", b"(1000000000,), }")
    assert lying != good and len(lying) == len(good)

    def npz_with(name: str, payload: bytes) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for key, value in arrays.items():
                if f"{key}.npy" != name:
                    zf.writestr(f"{key}.npy", _npy(value))
            zf.writestr(name, payload)
        return buf.getvalue()

    with pytest.raises(PolicyError, match="header declares shape"):
        CaptureNet.from_npz_bytes(npz_with("fc1.bias.npy", lying))
    # a zip bomb: 50 MB of zeros deflate to ~50 KB; refused before decompression
    with pytest.raises(PolicyError, match="over the 262144-byte limit"):
        CaptureNet.from_npz_bytes(npz_with("fc1.bias.npy", bytes(50_000_000)))
    with pytest.raises(PolicyError, match="climbs out of the archive root"):
        CaptureNet.from_npz_bytes(npz_with("../fc1.bias.npy", good))


def test_matches_the_trainers_qnetwork_after_learning(tmp_path):
    """The trainer's own ``QNetwork`` after some Adam steps, exported as its state_dict."""
    from aqr_field.training.capture_dqn import QNetwork

    torch.manual_seed(7)
    net = QNetwork()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.rand(256, 10)
    y = torch.randn(256, 5) * 3
    for _ in range(200):
        opt.zero_grad()
        loss = torch.mean((net(x) - y) ** 2)
        loss.backward()
        opt.step()
    path = tmp_path / "capture.npz"
    np.savez(path, **{k: v.detach().numpy() for k, v in net.state_dict().items()})
    capture = CaptureNet.from_npz(path)
    states = np.random.default_rng(7).random((10_000, 10)).astype(np.float32)
    got = capture.q_values(states)
    with torch.no_grad():
        as_float32 = net(torch.from_numpy(states)).numpy().astype(np.float64)
        single = np.stack([net(torch.from_numpy(s)).numpy() for s in states[:300]])
        exact = net.double()(torch.from_numpy(states).double()).numpy()
    # the same function: numpy equals the exported network evaluated in float64
    assert np.max(np.abs(got - exact)) < 1e-12
    # against torch's own float32 pass numpy is as close as float32 rounding allows: at
    # |Q| ~ 10 one float32 ulp is ~1e-6, and torch disagrees with itself by as much
    # between a batch and one state at a time
    scale = np.max(np.abs(exact))
    assert scale > 5  # trained to a realistic Q scale, so the bound below means something
    float32_noise = np.max(np.abs(single - as_float32[:300]))
    assert np.max(np.abs(got - as_float32)) < max(4 * float32_noise, 1e-6 * scale)
    np.testing.assert_array_equal(got.argmax(1)[:300], single.argmax(1))
