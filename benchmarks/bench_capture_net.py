"""Flight-time capture-network inference: numpy ``CaptureNet`` vs the torch network.

Side by side in one process, on the same weights (the shipped demo policy's capture
network loaded into the trainer's ``QNetwork``): one decision at a time (what the
capture drone does each step) and a 10,000-state batch, plus the agreement of the two
(with torch in float32, as trained, and in float64) and the cost of verifying a package.

    python benchmarks/bench_capture_net.py
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from aqr_field.policy.package import build_package, load_package
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.training.capture_dqn import QNetwork

DEMO = Path(__file__).resolve().parents[1] / "policies" / "demo.aqrpkg"


def _best_of(fn, repeat: int = 5, number: int = 1) -> float:
    """Best mean seconds per call over ``repeat`` rounds of ``number`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def main() -> None:
    torch.set_num_threads(1)
    demo = load_package(DEMO)
    capture = demo.capture
    net = QNetwork()
    net.load_state_dict({k: torch.from_numpy(v) for k, v in capture.to_arrays().items()})
    buf = io.BytesIO()
    np.savez(buf, **capture.to_arrays())

    rng = np.random.default_rng(0)
    one = rng.random(10).astype(np.float32)
    batch = rng.random((10_000, 10)).astype(np.float32)
    got = capture.q_values(batch)
    with torch.no_grad():
        ref32 = net(torch.from_numpy(batch)).numpy().astype(np.float64)
        ref64 = net.double()(torch.from_numpy(batch).double()).numpy()
        net.float()
    diff32 = float(np.max(np.abs(got - ref32)))
    diff64 = float(np.max(np.abs(got - ref64)))
    same_action = int(np.sum(got.argmax(1) == ref32.argmax(1)))

    def torch_one():
        with torch.no_grad():
            return int(net(torch.from_numpy(one)).argmax())

    def torch_batch():
        with torch.no_grad():
            return net(torch.from_numpy(batch))

    t_np1 = _best_of(lambda: capture.greedy_action(one), number=2000)
    t_th1 = _best_of(torch_one, number=2000)
    t_npb = _best_of(lambda: capture.q_values(batch), number=20)
    t_thb = _best_of(torch_batch, number=20)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ScoutQTable(rng.normal(size=(100, 5))).save(tmp / "q.json")
        (tmp / "c.npz").write_bytes(buf.getvalue())
        build_package(tmp / "q.json", tmp / "c.npz", tmp / "p.aqrpkg")
        t_load = _best_of(lambda: load_package(tmp / "p.aqrpkg"), number=50)

    print(f"capture network of {DEMO.name} (10-64-32-5), one CPU thread")
    print(f"max |Q| {np.max(np.abs(ref64)):.2f}; max |numpy - torch| over 10,000 states: "
          f"{diff32:.2e} (torch float32), {diff64:.2e} (torch float64)")
    print(f"greedy action equal to torch float32's on {same_action:,} of {len(batch):,} states")
    print(f"one decision   numpy {t_np1 * 1e6:8.1f} us   torch {t_th1 * 1e6:8.1f} us   "
          f"torch/numpy {t_th1 / t_np1:5.2f}x")
    print(f"10,000 states  numpy {t_npb * 1e3:8.2f} ms   torch {t_thb * 1e3:8.2f} ms   "
          f"torch/numpy {t_thb / t_npb:5.2f}x")
    print(f"load + verify a package (unsigned): {t_load * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
