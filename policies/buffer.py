"""A replay buffer of transitions in preallocated numpy arrays."""
from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Fixed-capacity ring buffer of (obs, action, reward, next obs, done), sampled uniformly with a seeded Generator."""

    def __init__(self, n_obs: int, n_act: int, capacity: int) -> None:
        self.obs = np.zeros((capacity, n_obs), dtype=np.float32)
        self.act = np.zeros((capacity, n_act), dtype=np.float32)
        self.rew = np.zeros(capacity, dtype=np.float32)
        self.nxt = np.zeros((capacity, n_obs), dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs, act, rew, nxt, done) -> None:
        """Add a batch of transitions (rows)."""
        for o, a, r, n, d in zip(obs, act, rew, nxt, done):
            i = self.pos
            self.obs[i], self.act[i], self.rew[i], self.nxt[i], self.done[i] = o, a, r, n, d
            self.pos = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The filled part of the buffer as tensors, and its position and size."""
        n = self.size
        tensors = {f"buffer.{k}": torch.from_numpy(getattr(self, k)[:n].copy())
                   for k in ("obs", "act", "rew", "nxt", "done")}
        return tensors, {"pos": self.pos, "size": self.size, "capacity": self.capacity}

    def load_state(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        """Restore what ``state`` returned (into a buffer of the same capacity and widths)."""
        if meta["capacity"] != self.capacity:
            raise ValueError(f"the saved buffer holds {meta['capacity']} transitions, this one {self.capacity}")
        n = int(meta["size"])
        for k in ("obs", "act", "rew", "nxt", "done"):
            getattr(self, k)[:n] = tensors[f"buffer.{k}"].numpy()
        self.size, self.pos = n, int(meta["pos"])

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        """n transitions drawn uniformly with replacement, as tensors."""
        if self.size == 0:
            raise ValueError("the replay buffer is empty")
        i = rng.integers(0, self.size, n)
        return tuple(torch.from_numpy(x[i]) for x in (self.obs, self.act, self.rew, self.nxt, self.done))
