"""The capture drone's learner: a 10-64-32-5 DQN with replay, a target network and Double DQN.

Targets (Eq. 3 and its Double DQN form, van Hasselt et al. 2016)::

    plain DQN:   y = r + gamma * max_a' Q_target(s', a')
    Double DQN:  y = r + gamma * Q_target(s', argmax_a' Q_online(s', a'))

Capture episodes only end by truncation, so every target bootstraps. Loss: mean squared
TD error over a minibatch of 64, Adam (lr 1e-3, betas 0.9/0.999). The target network is
a copy of the online one, refreshed every 10 episodes by the caller (``sync_target``).
Acting uses ``aqr_field.policy.capture_net.CaptureNet``, the numpy network that flies.
torch is imported here and only here (and in ``icm``): flight code never loads this.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from aqr_field.policy.capture_net import LAYER_NAMES, N_ACTIONS, STATE_DIM, CaptureNet
from aqr_field.training.icm import Curiosity

__all__ = ["QNetwork", "CaptureDQN"]


class QNetwork(nn.Module):
    """Input(10) -> Dense(64, ReLU) -> Dense(32, ReLU) -> Dense(5): Q-values per action."""

    def __init__(self, state_dim: int = 10, n_actions: int = 5):
        super().__init__()
        self.fc1 = nn.Linear(state_dim, 64)
        self.fc2 = nn.Linear(64, 32)
        self.fc3 = nn.Linear(32, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(torch.relu(self.fc2(torch.relu(self.fc1(x)))))


class CaptureDQN:
    """Online/target Q-networks and a replay buffer; optionally trains the ICM alongside.

    The capture drone acts during an episode from a numpy snapshot of the online
    network (``policy()``, the same ``CaptureNet`` that flies); at the episode end
    :meth:`end_episode` stores its transitions (with the curiosity bonus) and takes
    ``updates`` gradient steps. Each step's loss is the DQN minibatch loss plus, with
    ICM on, the forward-model loss on the next few of the episode's transitions in
    order, so the ICM sees every transition once, as in online learning, at the cost
    of one backward pass for both networks (docs/training.md: why per episode).

    Parameters
    ----------
    gamma, lr : float
        Discount and Adam learning rate.
    batch, buffer, learning_starts, updates : int
        Minibatch size, replay capacity, transitions before learning, gradient steps
        per episode.
    double_dqn : bool
        Double DQN targets (True) or Eq. 3 as printed.
    curiosity : Curiosity or None
        ICM forward model; ``beta`` weighs its bonus.
    seed : int
        Seeds replay sampling (torch is seeded by the caller).
    """

    def __init__(
        self,
        gamma: float = 0.9,
        lr: float = 1e-3,
        batch: int = 64,
        buffer: int = 20000,
        learning_starts: int = 500,
        updates: int = 8,
        double_dqn: bool = True,
        curiosity: Curiosity | None = None,
        beta: float = 0.1,
        seed: int = 0,
        state_dim: int = STATE_DIM,
        n_actions: int = N_ACTIONS,
    ):
        self.online = QNetwork(state_dim, n_actions)
        self.target = QNetwork(state_dim, n_actions)
        self.target.load_state_dict(self.online.state_dict())
        groups = [{"params": list(self.online.parameters()), "lr": lr}]
        if curiosity is not None:
            groups.append({"params": list(curiosity.model.parameters()), "lr": curiosity.lr})
        # one Adam over both networks: per-parameter state, so the same as two Adams,
        # but one fused step per update
        self.optimizer = torch.optim.Adam(groups, betas=(0.9, 0.999), fused=True)
        if curiosity is not None:
            curiosity.optimizer = self.optimizer
        self.gamma, self.batch, self.double_dqn = float(gamma), int(batch), bool(double_dqn)
        self.learning_starts, self.updates = int(learning_starts), int(updates)
        self.curiosity, self.beta = curiosity, float(beta)
        self.rng = np.random.default_rng(seed)
        cap = int(buffer)
        self._s = np.zeros((cap, state_dim), np.float32)
        self._a = np.zeros(cap, np.int64)
        self._r = np.zeros(cap, np.float32)
        self._s2 = np.zeros((cap, state_dim), np.float32)
        self.size, self._next = 0, 0
        self._policy = CaptureNet.from_arrays(self.arrays())

    def policy(self) -> CaptureNet:
        """Numpy snapshot of the online network, refreshed after every episode's updates."""
        return self._policy

    def act(self, state: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
        """Epsilon-greedy over the online network (numpy forward pass)."""
        if rng.random() < epsilon:
            return int(rng.integers(N_ACTIONS))
        return self._policy.greedy_action(state)

    def _store(self, s: np.ndarray, a: np.ndarray, r: np.ndarray, s2: np.ndarray) -> None:
        n, cap = len(a), self._s.shape[0]
        idx = (self._next + np.arange(n)) % cap
        self._s[idx], self._a[idx], self._r[idx], self._s2[idx] = s, a, r, s2
        self._next = int((self._next + n) % cap)
        self.size = min(self.size + n, cap)

    def end_episode(
        self, s: np.ndarray, a: np.ndarray, r_ex: np.ndarray, s2: np.ndarray
    ) -> np.ndarray:
        """Learn from one episode's transitions; returns the intrinsic rewards ``r_in``.

        ``r = r_ex + beta * r_in`` is what the replay buffer stores.
        """
        s, s2 = np.asarray(s, np.float32), np.asarray(s2, np.float32)
        a = np.asarray(a, np.int64)
        r_in = np.zeros(len(a), np.float32)
        if self.curiosity is not None:
            r_in = self.curiosity.rewards(s, a, s2)
        self._store(s, a, np.asarray(r_ex, np.float32) + self.beta * r_in, s2)
        if self.size >= max(self.learning_starts, self.batch):
            chunks = np.array_split(np.arange(len(a)), self.updates)
            for chunk in chunks:
                self._train_step(s[chunk], a[chunk], s2[chunk])
            self._policy = CaptureNet.from_arrays(self.arrays())
        elif self.curiosity is not None:
            self.curiosity.learn(s, a, s2)
        return r_in

    def observe(self, s: np.ndarray, a: int, r_ex: float, s2: np.ndarray) -> float:
        """Learn from one transition as it happens (the paper's online loop); returns ``r_in``.

        Stores ``r_ex + beta * r_in`` and, once the buffer holds ``learning_starts``
        transitions, takes one gradient step (DQN minibatch + the ICM on this transition)
        and refreshes the acting snapshot, so the next action already uses it.
        """
        s1 = np.asarray(s, np.float32)[None]
        s21 = np.asarray(s2, np.float32)[None]
        a1 = np.array([int(a)], np.int64)
        r_in = np.zeros(1, np.float32)
        if self.curiosity is not None:
            r_in = self.curiosity.rewards(s1, a1, s21)
        self._store(s1, a1, np.array([r_ex], np.float32) + self.beta * r_in, s21)
        if self.size >= max(self.learning_starts, self.batch):
            self._train_step(s1, a1, s21)
            self._policy = CaptureNet.from_arrays(self.arrays())
        elif self.curiosity is not None:
            self.curiosity.learn(s1, a1, s21)
        return float(r_in[0])

    def targets(self, r: torch.Tensor, s2: torch.Tensor, q_online_s2: torch.Tensor) -> torch.Tensor:
        """TD targets ``y`` (Eq. 3, or Double DQN) from rewards and next states."""
        with torch.no_grad():
            q_next = self.target(s2)
            if self.double_dqn:  # online network picks, target network evaluates
                best = q_online_s2.argmax(dim=1, keepdim=True)
                v_next = q_next.gather(1, best).squeeze(1)
            else:  # Eq. 3 as printed
                v_next = q_next.max(dim=1).values
            return r + self.gamma * v_next  # no terminal states: episodes are truncated

    def _dqn_loss(self) -> torch.Tensor:
        idx = self.rng.integers(0, self.size, size=self.batch)
        s, a = torch.from_numpy(self._s[idx]), torch.from_numpy(self._a[idx])
        r, s2 = torch.from_numpy(self._r[idx]), torch.from_numpy(self._s2[idx])
        n = self.batch
        q_both = self.online(torch.cat([s, s2]))  # one pass for Q(s) and Q(s')
        y = self.targets(r, s2, q_both[n:].detach())
        q = q_both[:n].gather(1, a.unsqueeze(1)).squeeze(1)
        return torch.mean((q - y) ** 2)

    def _train_step(self, s_icm: np.ndarray, a_icm: np.ndarray, s2_icm: np.ndarray) -> float:
        """One backward pass: DQN minibatch loss (+ ICM loss on a chunk of the episode)."""
        loss = self._dqn_loss()
        self.optimizer.zero_grad(set_to_none=True)
        if self.curiosity is not None and len(a_icm):
            (loss + self.curiosity.loss(s_icm, a_icm, s2_icm)).backward()
        else:
            loss.backward()
        self.optimizer.step()
        return loss.detach().item()

    def sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def arrays(self) -> dict[str, np.ndarray]:
        """The online network as float32 arrays ``fc1.weight .. fc3.bias``, (out, in) layout."""
        state = self.online.state_dict()
        return {
            f"{name}.{kind}": state[f"{name}.{kind}"].detach().numpy().astype(np.float32)
            for name in LAYER_NAMES
            for kind in ("weight", "bias")
        }
