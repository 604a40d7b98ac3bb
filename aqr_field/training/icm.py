"""Intrinsic curiosity for the capture drone: the ICM forward model's prediction error.

Eq. 5: ``phi_hat(s') = f(phi(s), a)``, Input(15) = phi(s) (10) + one-hot a (5) ->
Dense(32, ReLU) -> Dense(10). The intrinsic reward is the mean squared error of that
prediction, ``r_in = mean((phi_hat(s') - phi(s'))^2)`` (SPEC: Eq. 6 as printed is the
state change itself, which the text contradicts). ``r = r_ex + beta * r_in``, beta 0.1.
The model learns from every transition once, in order (Adam, lr 1e-3): in small
consecutive batches at the episode end, sharing the DQN's backward pass (see
``capture_dqn``), so the bonus fades where the agent has been.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["ForwardModel", "Curiosity"]


class ForwardModel(nn.Module):
    """Input(15) -> Dense(32, ReLU) -> Dense(10): the next state predicted from (phi, a)."""

    def __init__(self, state_dim: int = 10, n_actions: int = 5):
        super().__init__()
        self.fc1 = nn.Linear(state_dim + n_actions, 32)
        self.fc2 = nn.Linear(32, state_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(torch.relu(self.fc1(x)))


class Curiosity:
    """The forward model, its Adam optimiser, and the bonus it pays for surprise."""

    def __init__(self, lr: float = 1e-3, state_dim: int = 10, n_actions: int = 5):
        self.model = ForwardModel(state_dim, n_actions)  # initialised from torch's seeded stream
        self.lr = float(lr)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=lr, fused=True)
        self.n_actions = n_actions

    def _errors(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> torch.Tensor:
        """Per-transition ``mean((f(phi(s), a) - phi(s'))^2)`` over the 10 features."""
        one_hot = nn.functional.one_hot(torch.from_numpy(a), self.n_actions).float()
        x = torch.cat([torch.from_numpy(s), one_hot], dim=1)
        return torch.mean((self.model(x) - torch.from_numpy(s2)) ** 2, dim=1)

    def rewards(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """Intrinsic rewards ``r_in`` of transitions ``(n, 10), (n,), (n, 10)``, no learning."""
        with torch.no_grad():
            return self._errors(s, a, s2).numpy().astype(np.float32)

    def loss(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> torch.Tensor:
        """Mean prediction error of a batch, to be minimised."""
        return self._errors(s, a, s2).mean()

    def learn(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> float:
        """One Adam step on a batch of transitions; returns the loss before the step."""
        loss = self.loss(s, a, s2)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach().item()
