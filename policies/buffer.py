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

    def add_arrays(self, obs, act, rew, nxt, done) -> None:
        """Add many transitions at once (rows; they must fit in the buffer)."""
        n = len(rew)
        if self.pos + n > self.capacity:
            raise ValueError(f"{n} transitions do not fit in the buffer's remaining {self.capacity - self.pos}")
        sl = slice(self.pos, self.pos + n)
        self.obs[sl], self.act[sl], self.rew[sl], self.nxt[sl], self.done[sl] = obs, act, rew, nxt, done
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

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


class EpisodeBuffer:
    """Whole batches, kept as trajectories: transitions for TD learning and history windows for a world model.

    Per episode (one batch): the agent's inputs ``z`` at every row (T + 1 x n_in,
    normalised), the actions (T x 6), rewards (T) and ``done`` (T) of its steps,
    and for the world model the physical states at every row (T + 1 x S), the
    manipulated inputs held after each row (T + 1 x 7: row k holds the inputs over
    (t_k, t_k+1], a world model's history convention; the last row's is unused)
    and the times (T + 1). Steps ``first`` .. ``length - 1`` are transitions; the
    rows before ``first`` are history only (an imagined batch starts from a
    logged window). Episodes are written step by step (``begin``, ``write``), so
    a batch in progress is already sampled from. A ring of ``capacity`` episodes;
    sampling is uniform over the stored transitions. With ``n_plant`` > 0, also a plant state at every row
    (T + 1 x n_plant, float64; e.g. ``operators.mechanistic.TorchPlant.pack`` of the UKF's estimate), for a
    world model that starts from a state rather than a window.
    """

    FIELDS = ("z", "act", "rew", "done", "states", "inputs", "t", "first", "length", "imagined")

    def __init__(self, n_in: int, n_act: int, n_states: int, n_inputs: int, steps: int, capacity: int,
                 n_plant: int = 0) -> None:
        T = steps
        self.plant = np.zeros((capacity, T + 1, n_plant)) if n_plant else None
        self.z = np.zeros((capacity, T + 1, n_in), dtype=np.float32)
        self.act = np.zeros((capacity, T, n_act), dtype=np.float32)
        self.rew = np.zeros((capacity, T), dtype=np.float32)
        self.done = np.zeros((capacity, T), dtype=np.float32)
        self.states = np.zeros((capacity, T + 1, n_states), dtype=np.float32)
        self.inputs = np.zeros((capacity, T + 1, n_inputs), dtype=np.float32)
        self.t = np.zeros((capacity, T + 1), dtype=np.float32)
        self.first = np.zeros(capacity, dtype=np.int64)
        self.length = np.zeros(capacity, dtype=np.int64)
        self.imagined = np.zeros(capacity, dtype=bool)
        self.capacity, self.steps, self.size, self.pos = capacity, T, 0, 0

    def begin(self, n: int, rows0: dict, first: int = 0, imagined: bool = False) -> np.ndarray:
        """Open n episodes with their rows 0 .. first (``z``, ``states``, ``t``, ``inputs``: (n, first + 1, .));
        return their slots."""
        slots = (self.pos + np.arange(n)) % self.capacity
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        for name in ("z", "act", "rew", "done", "states", "inputs", "t"):
            getattr(self, name)[slots] = 0.0
        for name in ("z", "states", "t", "inputs"):
            getattr(self, name)[slots, :first + 1] = rows0[name]
        if self.plant is not None:
            self.plant[slots] = 0.0
            self.plant[slots, :first + 1] = rows0["plant"]
        self.first[slots], self.length[slots], self.imagined[slots] = first, first, imagined
        return slots

    def write(self, slots: np.ndarray, k: int, live: np.ndarray, z_next, act, rew, done, states_next, inputs,
              t_next, plant_next=None) -> None:
        """Step k of the live episodes: the action and inputs over (t_k, t_k+1], the reward, the next row."""
        s = slots[live]
        if self.plant is not None:
            self.plant[s, k + 1] = plant_next[live]
        self.act[s, k], self.rew[s, k], self.done[s, k] = act[live], rew[live], done[live]
        self.inputs[s, k] = inputs[live]
        self.z[s, k + 1], self.states[s, k + 1], self.t[s, k + 1] = z_next[live], states_next[live], t_next[live]
        self.length[s] = k + 1

    @property
    def transitions(self) -> int:
        return int((self.length[:self.size] - self.first[:self.size]).clip(min=0).sum())

    def sample_steps(self, n: int, rng: np.random.Generator, first: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(episode, step) pairs drawn uniformly over the stored transitions at steps k >= ``first``."""
        lo = np.maximum(self.first[:self.size], first)
        counts = np.maximum(self.length[:self.size] - lo, 0)
        total = int(counts.sum())
        if total == 0:
            raise ValueError("the episode buffer holds no steps to sample")
        flat = rng.integers(0, total, n)
        ends = np.cumsum(counts)
        e = np.searchsorted(ends, flat, side="right")
        k = flat - (ends[e] - counts[e]) + lo[e]
        return e, k

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        """n transitions (z, a, r, z', done) drawn uniformly, as tensors."""
        e, k = self.sample_steps(n, rng)
        return tuple(torch.from_numpy(x) for x in (self.z[e, k], self.act[e, k], self.rew[e, k],
                                                      self.z[e, k + 1], self.done[e, k]))
