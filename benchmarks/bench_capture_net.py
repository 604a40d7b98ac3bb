"""Flight-time capture-network inference: numpy ``CaptureNet`` vs the torch network.

Side by side in one process, on the same weights (the trainer's ``QNetwork``):
one decision at a time (what the capture drone does each step) and a 10,000-state
batch, plus the agreement of the two and the cost of verifying a package on load.

    python benchmarks/bench_capture_net.py
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.package import build_package, load_package
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.training.capture_dqn import QNetwork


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
    torch.manual_seed(0)
    net = QNetwork()
    state = net.state_dict()
    arrays = {k: v.detach().numpy().astype(np.float32) for k, v in state.items()}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    capture = CaptureNet.from_npz_bytes(buf.getvalue())

    rng = np.random.default_rng(0)
    one = rng.random(10).astype(np.float32)
    batch = rng.random((10_000, 10)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(batch)).numpy()
    diff = float(np.max(np.abs(capture.q_values(batch) - ref)))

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

    print("capture network 10-64-32-5, one CPU thread")
    print(f"max |numpy - torch| over 10,000 states: {diff:.2e}")
    print(f"one decision   numpy {t_np1 * 1e6:8.1f} us   torch {t_th1 * 1e6:8.1f} us   "
          f"torch/numpy {t_th1 / t_np1:5.2f}x")
    print(f"10,000 states  numpy {t_npb * 1e3:8.2f} ms   torch {t_thb * 1e3:8.2f} ms   "
          f"torch/numpy {t_thb / t_npb:5.2f}x")
    print(f"load + verify a package (unsigned): {t_load * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
