"""The scout's learner: tabular Watkins Q-learning with replay and gated epsilon (SPEC).

Eq. 1, online after every step and again over a replay batch at each episode end::

    Q[s, a] <- Q[s, a] + alpha * (r + gamma * max_a' Q[s', a'] - Q[s, a])

The 200-step cap is a truncation, so every target bootstraps from ``s'``.
Epsilon is multiplied by 0.995 only when the 100-episode EMA of the episode reward
improves on its best, or after 15 episodes without improvement.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EpsilonGate", "ScoutQLearner", "ReplayBuffer"]


class EpsilonGate:
    """Performance-gated epsilon annealing.

    Parameters
    ----------
    epsilon : float
        Starting exploration rate (1.0).
    decay : float
        Factor applied when the gate opens (0.995).
    ema_episodes : int
        Span N of the reward EMA; weight ``2 / (N + 1)`` (the usual N-period EMA).
    patience : int
        Stagnant episodes after which epsilon decays anyway (15).
    minimum : float
        Floor (the paper has none: 0).
    """

    def __init__(
        self,
        epsilon: float = 1.0,
        decay: float = 0.995,
        ema_episodes: int = 100,
        patience: int = 15,
        minimum: float = 0.0,
    ):
        self.epsilon = float(epsilon)
        self.decay, self.patience, self.minimum = float(decay), int(patience), float(minimum)
        self.weight = 2.0 / (ema_episodes + 1)
        self.ema: float | None = None
        self.best = -np.inf
        self.stagnant = 0

    def update(self, episode_reward: float) -> bool:
        """Feed one episode's total reward; returns whether epsilon decayed."""
        r = float(episode_reward)
        self.ema = r if self.ema is None else self.ema + self.weight * (r - self.ema)
        if self.ema > self.best:
            self.best = self.ema
            self.stagnant = 0
            decayed = True
        else:
            self.stagnant += 1
            decayed = self.stagnant >= self.patience
            if decayed:
                self.stagnant = 0
        if decayed:
            self.epsilon = max(self.minimum, self.epsilon * self.decay)
        return decayed


class ReplayBuffer:
    """Ring buffer of integer transitions ``(s, a, r, s')``."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.s = np.zeros(self.capacity, np.int64)
        self.a = np.zeros(self.capacity, np.int64)
        self.r = np.zeros(self.capacity, np.float64)
        self.s2 = np.zeros(self.capacity, np.int64)
        self.size = 0
        self._next = 0

    def add(self, s: int, a: int, r: float, s2: int) -> None:
        i = self._next
        self.s[i], self.a[i], self.r[i], self.s2[i] = s, a, r, s2
        self._next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Indices of ``n`` stored transitions drawn uniformly with replacement."""
        return rng.integers(0, self.size, size=n)


class ScoutQLearner:
    """Q-table ``(n_states, n_actions)`` learned by Eq. 1, epsilon-greedy behaviour.

    Parameters
    ----------
    n_states, n_actions : int
    alpha, gamma : float
        Eq. 1 step size and discount (0.1, 0.9).
    replay_capacity, replay_batch : int
        Replay buffer size and the batch replayed at each episode end (2000, 32).
    gate : EpsilonGate
    """

    def __init__(
        self,
        n_states: int = 100,
        n_actions: int = 5,
        alpha: float = 0.1,
        gamma: float = 0.9,
        replay_capacity: int = 2000,
        replay_batch: int = 32,
        gate: EpsilonGate | None = None,
    ):
        self.q = np.zeros((n_states, n_actions))
        self.alpha, self.gamma = float(alpha), float(gamma)
        self.replay = ReplayBuffer(replay_capacity)
        self.replay_batch = int(replay_batch)
        self.gate = gate or EpsilonGate()

    @property
    def epsilon(self) -> float:
        return self.gate.epsilon

    def act(self, s: int, rng: np.random.Generator) -> int:
        """Epsilon-greedy; ties among greedy actions broken at random."""
        n = self.q.shape[1]
        if rng.random() < self.gate.epsilon:
            return int(rng.integers(n))
        row = self.q[s]
        best = np.flatnonzero(row == row.max())
        return int(best[0] if best.size == 1 else best[rng.integers(best.size)])

    def update(self, s: int, a: int, r: float, s2: int) -> float:
        """Eq. 1 on one transition; returns the TD error."""
        td = r + self.gamma * self.q[s2].max() - self.q[s, a]
        self.q[s, a] += self.alpha * td
        return float(td)

    def observe(self, s: int, a: int, r: float, s2: int) -> None:
        """Learn from a fresh transition and store it for replay."""
        self.update(s, a, r, s2)
        self.replay.add(s, a, r, s2)

    def end_episode(self, episode_reward: float, rng: np.random.Generator) -> bool:
        """Replay a batch through Eq. 1, then feed the epsilon gate; returns whether it decayed."""
        if self.replay.size and self.replay_batch:
            b = self.replay
            for i in b.sample(self.replay_batch, rng):
                self.update(int(b.s[i]), int(b.a[i]), float(b.r[i]), int(b.s2[i]))
        return self.gate.update(episode_reward)
