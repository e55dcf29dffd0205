"""Agents: the replay buffer, TD3's contract (learning lowers its losses, determinism, save/load), `policies train`."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from policies.buffer import ReplayBuffer
from policies.networks import PolicyError, load_checkpoint, load_policy
from policies.td3 import TD3, TD3Config
from policies.train import AgentConfig, train_agent

from .inprocess import run_main

TINY = dict(steps=480, envs=2, start_steps=240, eval_seeds=(101,))


def _batch(n_obs=5, n_act=2, n=256, seed=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n_obs, n_act, 300)
    obs = rng.standard_normal((n, n_obs))
    act = rng.uniform(-1, 1, (n, n_act))
    buf.add(obs, act, obs[:, 0] + act[:, 0], rng.standard_normal((n, n_obs)), (rng.random(n) < 0.1))
    return buf, rng


def test_the_replay_buffer_wraps_and_samples_what_was_added():
    buf = ReplayBuffer(3, 2, 4)
    for i in range(6):
        buf.add([[i] * 3], [[i, -i]], [i], [[i + 1] * 3], [i == 5])
    assert buf.size == 4 and buf.pos == 2
    assert sorted(buf.rew.tolist()) == [2, 3, 4, 5]
    o, a, r, n, d = buf.sample(50, np.random.default_rng(0))
    assert o.shape == (50, 3) and a.shape == (50, 2) and r.shape == (50,)
    assert torch.equal(o[:, 0], r) and torch.equal(n[:, 0], r + 1) and torch.equal(d, (r == 5).float())
    with pytest.raises(ValueError):
        ReplayBuffer(3, 2, 4).sample(1, np.random.default_rng(0))


def test_td3_updates_lower_its_critic_and_actor_losses():
    buf, rng = _batch()
    agent = TD3(5, 2, TD3Config(hidden=32), seed=0)
    batch = buf.sample(256, rng)
    a = agent.actor(batch[0])
    assert a.shape == (256, 2) and float(a.detach().abs().max()) <= 1.0
    before = float(agent.critic_loss(*batch).detach())
    for _ in range(30):
        agent.update(batch)
    assert float(agent.critic_loss(*batch).detach()) < 0.5 * before
    q_before = float(agent.actor_loss(batch[0]).detach())
    for _ in range(10):
        loss = agent.actor_loss(batch[0])
        agent.opt_actor.zero_grad()
        loss.backward()
        agent.opt_actor.step()
    assert float(agent.actor_loss(batch[0]).detach()) < q_before
    assert agent.updates == 30


def test_training_is_deterministic_and_the_checkpoint_round_trips(tmp_path):
    f1, r1 = train_agent(AgentConfig(**TINY), tmp_path / "a", log=lambda s: None)
    f2, r2 = train_agent(AgentConfig(**TINY), tmp_path / "b", log=lambda s: None)
    assert (f1 / "model.safetensors").read_bytes() == (f2 / "model.safetensors").read_bytes()
    # updates start once the buffer holds a batch (256): 2 per vector step from step 256 to 480
    assert r1["eval_yield_kg"] == r2["eval_yield_kg"] and r1["updates"] == 226 and r1["plant_steps"] == 480
    f3, _ = train_agent(AgentConfig(**{**TINY, "seed": 1}), tmp_path / "c", log=lambda s: None)
    assert (f3 / "model.safetensors").read_bytes() != (f1 / "model.safetensors").read_bytes()
    config, weights = load_checkpoint(f1)
    assert set(weights) == {"actor", "critic1", "critic2"} and config.obs == "online"
    pol = load_policy(f1)
    obs = np.random.default_rng(0).normal(np.array(config.obs_mean), np.array(config.obs_std), (7, len(config.obs_mean)))
    a = pol.act(obs.astype(np.float32))
    assert a.shape == (7, 6) and np.array_equal(a, load_policy(f1).act(obs.astype(np.float32)))
    card = (f1 / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: \"pendata\"") and f"{r1['eval_yield_kg']:.2f}" in card
    with pytest.raises(ValueError, match="not an empty folder"):
        train_agent(AgentConfig(**TINY), tmp_path / "a")


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "policies.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def cli_agent(tmp_path_factory):
    out = tmp_path_factory.mktemp("agent") / "td3-agent"
    r = _cli("train", "td3", "--steps", "480", "--envs", "2", "--start-steps", "240", "--eval-seeds", "101",
             "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    return out


BAD_CLI = [
    (["evaluate", "--policy", "{bad}", "--seeds", "1"], "corrupt"),
    (["evaluate", "--policy", "{old}", "--seeds", "1"], "schema version"),
    (["evaluate", "--policy", "{alien}", "--seeds", "1"], "unknown algorithm 'sac'"),
    (["train", "td3", "--steps", "0", "--out", "{tmp}/x"], "steps must be"),
    (["train", "td3", "--obs", "x"], "--obs"),
    (["train", "td3", "--out", "{out}"], "not an empty folder"),
    (["train", "td3", "--out", "{out}/config.json"], "not an empty folder"),
    (["evaluate", "--policy", "recipe", "--seeds", "1", "--json", "{tmp}/no/e.json"], "does not exist"),
    (["evaluate", "--policy", "mpc:mlp-pensim-v1", "--obs", "oracle", "--seeds", "1", "--mpc-minutes", "inf"],
     "multiple of the plant's"),
    (["evaluate", "--policy", "mpc:mlp-pensim-v1", "--obs", "oracle", "--seeds", "1", "--mpc-minutes", "14400"],
     "longer than the world model's"),
    (["evaluate", "--policy", "recipe", "--seeds", "1", "--json", "{tmp}"], "is a folder"),
    (["evaluate", "--policy", "recipe", "--seeds", "1", "--json", "{tmp}/f.json", "--figure", "{tmp}"], "is a folder"),
    (["evaluate", "--policy", "recipe", "--seeds", "1", "--track", "X=nan"], "finite number"),
    (["evaluate", "--policy", "fno-pensim-v1", "--seeds", "1"], "is a world-model, not a policy"),
    (["evaluate", "--policy", "mpc:{out}", "--obs", "oracle", "--seeds", "1"], "is a policy, not a world-model"),
    (["train", "td3", "--gamma", "nan", "--out", "{tmp}/x"], "gamma must be"),
    (["train", "td3", "--gamma", "1.5", "--out", "{tmp}/x"], "gamma must be"),
    (["train", "td3", "--seed", "-1", "--out", "{tmp}/x"], "seed must be"),
    (["train", "td3", "--envs", "100000", "--out", "{tmp}/x"], "envs must be at most"),
    (["train", "td3", "--eval-seeds", "3-1", "--out", "{tmp}/x"], "runs backwards"),
    (["train", "td3", "--out", "{out}/config.json/x"], "is not a folder"),
    (["train", "td3", "--resume", "--out", "{tmp}/x"], "holds no training state"),
    (["train", "td3", "--resume", "--steps", "240", "--out", "{out}"], "already taken 480 steps"),
    (["train", "td3", "--resume", "--steps", "960", "--gamma", "0.5", "--out", "{out}"],
     "--gamma 0.5: the run being resumed has 0.99"),
    (["evaluate", "--policy", "{tmp}", "--seeds", "1"], "no config.json"),
    (["train", "sac"], "invalid choice"),
]


@pytest.mark.parametrize("args,msg", BAD_CLI)
def test_policies_cli_refuses_bad_input(cli_agent, tmp_path, args, msg):
    out = cli_agent
    cfg = json.loads((out / "config.json").read_text())
    for name, config, weights in (("bad", cfg, b"not a safetensors file"),
                                  ("old", {**cfg, "schema_version": 0}, None),
                                  ("alien", {**cfg, "algo": "sac"}, None)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(config))
        (tmp_path / name / "model.safetensors").write_bytes(weights or (out / "model.safetensors").read_bytes())
    names = {"bad": tmp_path / "bad", "old": tmp_path / "old", "alien": tmp_path / "alien", "tmp": tmp_path,
             "out": out}
    r = run_main("policies.cli", *[a.format(**names) for a in args])
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "x").exists() and not (tmp_path / "f.json").exists()


def test_policies_train_then_evaluate_the_checkpoint(cli_agent, tmp_path):
    out = cli_agent
    record = json.loads((out / "config.json").read_text())["training"]["record"]
    r = _cli("evaluate", "--policy", f"recipe,{out}", "--seeds", "101", "--json", str(tmp_path / "e.json"))
    assert r.returncode == 0, r.stderr
    assert "| td3-agent |" in r.stdout
    res = json.loads((tmp_path / "e.json").read_text())
    assert res[1]["per_batch"][0]["yield_kg"] == record["eval_yield_kg"]     # the card's figure, reproduced

    with pytest.raises(PolicyError, match="no such"):
        load_policy(tmp_path / "missing")
