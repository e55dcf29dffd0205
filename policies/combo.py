"""COMBO (Yu et al. 2021): CQL whose offline stage also learns from a world model's short rollouts.

A world model trained on the same dataset steps the actor (its own samples, SAC's actor; the deterministic
one with TD3's exploration noise) for
``rollout_length`` steps from logged windows of the data, every ``rollout_every`` offline updates; a
model buffer keeps the last ``rollout_retain`` rounds. Each offline mini-batch draws ``model_ratio`` of
its rows from it, the rest from the dataset. The critics' TD loss reads both; the conservative penalty
(``policies.cql.CQL.penalty`` with ``split``) takes its logsumexp over sampled actions at the states of the
mixed batch (COMBO's rho "mix", OfflineRL-Kit's default) and pushes Q up at the data's own (s, a) alone:
values the model alone promises are held down, those the data shows are kept, and what the model knows of
the inputs' effect reaches the actor through the critics. The logsumexp at the rollouts' states alone (rho
"model") diverged on the development seeds (the critic loss from -2 to +222 and the actor -350 kg against
the recipe on seeds 201-210 by 10,000 updates, ``scripts/ablate_cql.py --variants combo``): at the data's
states nothing then held down the actions the data does not show. Nothing but the dataset is used: the
model must have been trained on it (its fingerprint).

What the actor sees is the hybrid agent's (``policies.hybrid.ModelView``): the time and the world model's
state channels, normalised by its statistics; the dataset's rows give them from its true states (the
``oracle`` set's columns), the rollouts from the model's predictions, the plant from the ``estimated``
set's UKF estimates (or the ``oracle`` set's states).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pendata.env import ENV_ACTIONS, OBS_SETS

from .buffer import ReplayBuffer
from .networks import PolicyError, explore


class ModelRollouts:
    """The COMBO side of an offline stage: the dataset in the world model's view, and its rollouts."""

    def __init__(self, cql, obs: str, recipe: np.ndarray, dt_h: float, gamma: float, reward_scale: float,
                 dataset_source: dict) -> None:
        from operators import load_pretrained
        from operators.base import ModelError
        from operators.data import load_for_model

        from .hybrid import Imagination, ModelView

        try:
            model = load_pretrained(cql.model)
        except ModelError as exc:
            raise PolicyError(f"--model {exc}") from None
        self.view = view = ModelView(model)
        try:
            view.columns(OBS_SETS[obs])
        except ValueError as exc:
            raise PolicyError(f"--obs {obs}: {exc}") from None
        fp = model.config.dataset.get("fingerprint")
        if not fp or fp != dataset_source.get("fingerprint"):
            mine = dataset_source.get("fingerprint") or ""
            raise PolicyError(f"--model {cql.model}: trained on {model.config.dataset.get('id', '?')} (fingerprint "
                              f"{(fp or '')[:12]}), not on --dataset {cql.dataset} ({mine[:12]}): COMBO's model "
                              "learns from the offline data itself")
        self.model, self.cql = model, cql
        self.imag = Imagination(model, view, recipe, dt_h, gamma, reward_scale, horizon=1, batch=1)
        tr = load_for_model(dataset_source.get("path") or cql.dataset, "train", model.config,
                            Path(cql.root) if cql.root else None)
        self.states, self.actions = tr.states, tr.actions
        self.t = tr.t.astype(np.float32)
        n = self.imag.n_hist
        T = min(self.states.shape[1], recipe.shape[0])
        # a window ends at row k (n - 1 <= k < T) where its n rows are all finite (a batch ended early has NaN)
        finite = np.isfinite(self.states).all(-1) & np.isfinite(self.actions).all(-1)
        c = np.concatenate([np.zeros((finite.shape[0], 1)), np.cumsum(finite, 1)], axis=1)
        ok = np.zeros_like(finite)
        ok[:, n - 1:] = (c[:, n:] - c[:, :-n]) == n
        ok[:, T:] = False
        self.ends = np.argwhere(ok)                             # (M, 2): batch, k0
        if not len(self.ends):
            raise PolicyError(f"--dataset {cql.dataset}: no {n}-point window to start the model's rollouts from")
        self.buffer = ReplayBuffer(len(view.names), len(ENV_ACTIONS),
                                   cql.rollout_starts * cql.rollout_length * cql.rollout_retain)
        self.rounds, self.steps = 0, 0

    def real(self, data) -> tuple[np.ndarray, np.ndarray]:
        """The dataset's observations and next observations (``oracle`` set) in the view's encoding."""
        cols = self.view.columns(data.obs_names)
        enc = lambda o: ((o[:, cols] - self.view.mean) / self.view.std).astype(np.float32)
        return enc(data.observations), enc(data.next_observations)

    def rollout(self, actor, noise: float, rng: np.random.Generator, groups: int = 10) -> dict:
        """A round: ``rollout_starts`` rollouts from random windows (in ``groups`` start times), into the buffer."""
        from operators.base import History

        cql, view, n = self.cql, self.view, self.imag.n_hist
        if self.buffer.pos + cql.rollout_starts * cql.rollout_length > self.buffer.capacity:
            self.buffer.pos = 0                                   # the ring's oldest round goes
        per = -(-cql.rollout_starts // groups)
        gen = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
        rewards, added = [], 0
        for g in range(groups):
            m = min(per, cql.rollout_starts - g * per)
            if m <= 0:
                break
            k0 = int(self.ends[rng.integers(len(self.ends)), 1])
            cand = self.ends[self.ends[:, 1] == k0, 0]
            b = cand[rng.integers(len(cand), size=m)]
            rows = np.arange(k0 - n + 1, k0 + 1)
            h = History(torch.from_numpy(self.states[b[:, None], rows]),
                        torch.from_numpy(self.actions[b[:, None], rows]),
                        torch.from_numpy(self.t[b[:, None], rows]))
            z = [view.encode(h.states[:, -1], h.t[:, -1]).numpy()]
            out = {"obs": [], "act": [], "rew": [], "nxt": [], "done": []}

            def act(zz, k):
                with torch.no_grad():
                    if hasattr(actor, "sample"):        # SAC's actor acts by its own samples, as COMBO's does
                        return actor.sample(zz, None, gen)[0].numpy()
                    a = actor(zz).numpy()
                return explore(actor, a, noise, rng)

            def on_step(k, st, out=out, z=z):
                live = st["live"]
                out["obs"].append(z[-1][live])
                for key, src in (("act", "act"), ("rew", "rew"), ("nxt", "z_next"), ("done", "done")):
                    out[key].append(st[src][live])
                z.append(st["z_next"])

            self.imag.episodes(h, k0, act, 0.0, 0.0, on_step, until=k0 + cql.rollout_length)
            arr = {k: np.concatenate(v) for k, v in out.items()}
            self.buffer.add_arrays(arr["obs"], arr["act"], arr["rew"].astype(np.float32), arr["nxt"],
                                   arr["done"].astype(np.float32))
            rewards.append(arr["rew"])
            added += len(arr["rew"])
        self.rounds += 1
        self.steps += added
        return {"transitions": added, "mean_reward_kg": float(np.concatenate(rewards).mean())}
