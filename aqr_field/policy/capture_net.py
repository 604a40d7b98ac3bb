"""The capture drone's DQN (D -> 64 -> 32 -> 5, ReLU) evaluated in numpy at flight time.

D is the capture state's size: 10 for ``capture.state: paper`` (Eq. 2), 10 + 2 x subcells
for ``seen`` (``aqr_field.policy.capture_state``); it is read from ``fc1.weight``.

Training exports the torch network's ``state_dict`` as float32 arrays in torch's
``(out_features, in_features)`` layout under the keys ``fc1.weight, fc1.bias, ...,
fc3.bias``. Inference accumulates in float64, so it agrees with the float32 torch
forward pass to well under 1e-6 on the [0, 1] inputs the capture state is made of.
No torch import here: this module is loaded by ``aqr-fly fly`` and ``inspect``.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.lib import format as npy_format

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import PolicyError
from aqr_field.policy.archive import read_members
from aqr_field.policy.capture_state import STATE_DIM, state_kind_of_dim

__all__ = [
    "ACTIONS",
    "LAYER_NAMES",
    "STATE_DIM",
    "HIDDEN",
    "N_ACTIONS",
    "STATE_FEATURES",
    "CaptureNet",
    "state_features",
]

ACTIONS = ("N", "S", "E", "W", "CAPTURE")
CAPTURE = ACTIONS.index("CAPTURE")
HIDDEN = (64, 32)
N_ACTIONS = len(ACTIONS)
LAYER_NAMES = ("fc1", "fc2", "fc3")
# Eq. 2 as ``policy.capture_state`` builds it; every feature is already in [0, 1].
STATE_FEATURES = (
    ("x_n", "capture-subgrid column / (sub_cols - 1); 0 = the region's west edge cell"),
    ("z_n", "capture-subgrid row / (sub_rows - 1); 0 = the region's south edge cell"),
    ("col_n", "scout-grid column below the drone / (cols - 1)"),
    ("row_n", "scout-grid row below the drone / (rows - 1)"),
    ("Q_N", "scout max-Q of the northern neighbour, min-max normalised over the table; 0 off-grid"),
    ("Q_S", "scout max-Q of the southern neighbour, min-max normalised over the table; 0 off-grid"),
    ("Q_E", "scout max-Q of the eastern neighbour, min-max normalised over the table; 0 off-grid"),
    ("Q_W", "scout max-Q of the western neighbour, min-max normalised over the table; 0 off-grid"),
    ("steps_n", "capture steps taken / step budget, capped at 1"),
    ("eps", "exploration rate the network acts with (the deployment epsilon at flight)"),
)
_MAX_ARRAY_BYTES = 256 * 1024  # the largest real array (fc2.weight, or seen's fc1) is 16 KB
MAX_NPZ_BYTES = 8 * _MAX_ARRAY_BYTES  # the arrays and the zip around them


def _layer_shapes(state_dim: int) -> tuple[tuple[int, int], ...]:
    return ((HIDDEN[0], state_dim), (HIDDEN[1], HIDDEN[0]), (N_ACTIONS, HIDDEN[1]))


def state_features(state_dim: int) -> list[tuple[str, str]]:
    """(name, meaning) of every input of a ``state_dim`` network (paper, or seen)."""
    kind = state_kind_of_dim(state_dim)
    if kind is None:
        raise PolicyError(f"capture network: input size {state_dim} is neither the paper's "
                          f"{STATE_DIM} nor a seen state (10 + 2 x subcells)")
    out = list(STATE_FEATURES)
    n = kind[1]
    out += [(f"framed_{i}", f"subcell {i} (row-major) already framed this episode")
            for i in range(n)]
    out += [(f"positives_{i}", f"scout-detected positives in subcell {i} / 3, capped at 1")
            for i in range(n)]
    return out


@dataclass(frozen=True)
class CaptureNet:
    """A validated D-64-32-5 ReLU MLP (D: the state size, from ``fc1.weight``).

    ``weights[i]`` has torch's ``(out, in)`` shape; ``epsilon`` is the deployment
    exploration rate ``act`` uses (and the value the ``eps`` input should carry).
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    epsilon: float = 0.0

    def __post_init__(self) -> None:
        if len(self.weights) != len(LAYER_NAMES) or len(self.biases) != len(LAYER_NAMES):
            raise PolicyError(
                f"capture network: expected {len(LAYER_NAMES)} layers, "
                f"got {len(self.weights)} weights and {len(self.biases)} biases"
            )
        first = np.shape(self.weights[0])
        dim = int(first[1]) if len(first) == 2 else STATE_DIM
        if state_kind_of_dim(dim) is None:
            dim = STATE_DIM  # not a state size: the shape check below names fc1.weight
        weights, biases = [], []
        layers = zip(LAYER_NAMES, _layer_shapes(dim), self.weights, self.biases, strict=True)
        for name, shape, w, b in layers:
            weights.append(_checked(f"{name}.weight", w, shape))
            biases.append(_checked(f"{name}.bias", b, (shape[0],)))
        object.__setattr__(self, "weights", tuple(weights))
        object.__setattr__(self, "biases", tuple(biases))
        eps = float(self.epsilon)
        if not 0.0 <= eps <= 1.0:
            raise PolicyError(f"capture network: deployment epsilon {eps} is outside [0, 1]")
        object.__setattr__(self, "epsilon", eps)

    # -- construction -------------------------------------------------------------------

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], epsilon: float = 0.0) -> CaptureNet:
        """Build from a ``state_dict``-like mapping (``fc1.weight`` ... ``fc3.bias``)."""
        expected = {f"{n}.{p}" for n in LAYER_NAMES for p in ("weight", "bias")}
        missing = sorted(expected - set(arrays))
        extra = sorted(set(arrays) - expected)
        if missing:
            raise PolicyError(f"capture network: missing array(s) {', '.join(missing)}")
        if extra:
            raise PolicyError(f"capture network: unexpected array(s) {', '.join(extra)}")
        return cls(
            weights=tuple(arrays[f"{n}.weight"] for n in LAYER_NAMES),
            biases=tuple(arrays[f"{n}.bias"] for n in LAYER_NAMES),
            epsilon=epsilon,
        )

    @classmethod
    def from_npz_bytes(
        cls, data: bytes, epsilon: float = 0.0, name: str = "capture.npz"
    ) -> CaptureNet:
        """Parse npz bytes without ``np.load`` and without ever unpickling.

        Each ``.npy`` member's header is read first; object dtypes (pickles) are
        refused and the declared shape must account for exactly the member's bytes,
        so a lying header cannot make numpy allocate more than the archive holds.
        """
        if not data.startswith(b"PK\x03\x04"):
            kind = "a pickle stream" if data[:1] == b"\x80" else "not an npz (zip) archive"
            raise PolicyError(f"{name}: {kind}; refusing to load capture weights")
        members = read_members(
            data,
            label=name,
            error=PolicyError,
            max_members=2 * len(LAYER_NAMES) + 2,
            max_member_bytes=_MAX_ARRAY_BYTES,
            max_total_bytes=4 * _MAX_ARRAY_BYTES,
        )
        arrays = {}
        for member, raw in members.items():
            key = member.removesuffix(".npy")
            arrays[key] = _read_npy(raw, f"{name}: {key}")
        try:
            return cls.from_arrays(arrays, epsilon=epsilon)
        except PolicyError as err:
            raise PolicyError(f"{name}: {str(err).removeprefix('capture network: ')}") from None

    @classmethod
    def from_npz(cls, path: str | os.PathLike, epsilon: float = 0.0) -> CaptureNet:
        """Load ``capture.npz`` as written by ``aqr-fly train``."""
        try:
            data = read_bounded(path, MAX_NPZ_BYTES)
        except FileRefused as err:
            raise PolicyError(f"{path}: {err}; refusing to read it as capture weights") from None
        except OSError as err:
            raise PolicyError(f"{path}: cannot read capture weights ({err.strerror})") from None
        return cls.from_npz_bytes(data, epsilon=epsilon, name=str(path))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The float32 ``state_dict`` layout, for writing back to npz."""
        out: dict[str, np.ndarray] = {}
        for name, w, b in zip(LAYER_NAMES, self.weights, self.biases, strict=True):
            out[f"{name}.weight"] = w.astype(np.float32)
            out[f"{name}.bias"] = b.astype(np.float32)
        return out

    def to_npz_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **self.to_arrays())
        return buf.getvalue()

    # -- inference ----------------------------------------------------------------------

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """Q-values for a batch of capture states: ``(n, 10) -> (n, 5)`` (or ``(10,) -> (5,)``)."""
        x = np.asarray(states, dtype=np.float64)
        single = x.ndim == 1
        if single:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise PolicyError(
                f"capture state must have shape (n, {self.state_dim}), got {x.shape}"
            )
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w.T + b  # y = x W^T + b, torch.nn.Linear
            if i < last:
                x = np.maximum(x, 0.0)  # ReLU
        return x[0] if single else x

    def greedy_action(self, state: np.ndarray, allowed: np.ndarray | None = None) -> int:
        """The best action, or the best among ``allowed`` (a boolean mask over the 5)."""
        q = self.q_values(state)
        if allowed is not None:
            q = np.where(_check_mask(allowed), q, -np.inf)
        return int(np.argmax(q))

    def act(
        self, state: np.ndarray, rng: np.random.Generator, allowed: np.ndarray | None = None
    ) -> int:
        """Epsilon-greedy with the deployment epsilon: a random action with probability eps.

        ``allowed`` masks actions that would waste a step in flight (a second frame of the
        same subcell, a move off the subgrid); exploration draws among the allowed too.
        """
        if self.epsilon > 0.0 and rng.random() < self.epsilon:
            choices = np.arange(N_ACTIONS) if allowed is None else np.flatnonzero(
                _check_mask(allowed)
            )
            return int(rng.choice(choices))
        return self.greedy_action(state, allowed)

    # -- description --------------------------------------------------------------------

    @property
    def state_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def state_kind(self) -> str:
        """``paper`` (Eq. 2) or ``seen``, from the input size."""
        return state_kind_of_dim(self.state_dim)[0]

    @property
    def n_parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in zip(self.weights, self.biases, strict=True)))

    def architecture(self) -> dict:
        """A JSON-ready description: layer sizes, activation, parameter count, actions."""
        return {
            "kind": "mlp",
            "layers": [self.state_dim, *HIDDEN, N_ACTIONS],
            "state": self.state_kind,
            "activation": "relu",
            "output": "linear (one Q-value per action)",
            "weight_layout": "torch nn.Linear (out_features, in_features), float32",
            "array_names": [f"{n}.{p}" for n in LAYER_NAMES for p in ("weight", "bias")],
            "parameters": self.n_parameters,
            "actions": list(ACTIONS),
        }


def _read_npy(raw: bytes, label: str) -> np.ndarray:
    """One ``.npy`` member, header checked before any data is read (never unpickled)."""
    fp = io.BytesIO(raw)
    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npy_format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"npy format version {version}")
    except (ValueError, OSError, SyntaxError) as err:
        raise PolicyError(f"{label}: not a valid .npy array ({err})") from None
    if dtype.hasobject:
        raise PolicyError(f"{label}: holds pickled (object) data; refusing")
    count = int(np.prod(shape, dtype=np.int64))
    expected = fp.tell() + count * dtype.itemsize
    if expected != len(raw):
        raise PolicyError(
            f"{label}: header declares shape {shape} ({expected} bytes) but the member "
            f"holds {len(raw)} bytes"
        )
    flat = np.frombuffer(raw, dtype=dtype, count=count, offset=fp.tell())
    return flat.reshape(shape, order="F" if fortran else "C").copy()


def _checked(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype == object or arr.dtype.kind not in "fiu":
        raise PolicyError(f"capture network: {name} has dtype {arr.dtype}, expected float")
    if arr.shape != shape:
        raise PolicyError(
            f"capture network: {name} has shape {tuple(arr.shape)}, expected {shape}"
        )
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise PolicyError(f"capture network: {name} holds non-finite values (NaN or inf)")
    arr.setflags(write=False)
    return arr


def _check_mask(allowed: np.ndarray) -> np.ndarray:
    mask = np.asarray(allowed, dtype=bool)
    if mask.shape != (N_ACTIONS,) or not mask.any():
        raise ValueError(f"allowed must be {N_ACTIONS} booleans with at least one True")
    return mask
