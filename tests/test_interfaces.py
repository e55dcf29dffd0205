"""The seams between the packages: public interfaces only, one-way layers, one encoding, one zoo, resumable agents."""
import argparse
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pendata.env import DEVIATION, ENV_ACTIONS, INPUTS, ROW_NAMES, PenSimEnv, PenSimVectorEnv, deviation_inputs

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("pendata", "operators", "policies")


def _modules(where):
    for path in sorted((REPO / where).rglob("*.py")):
        yield path, ast.parse(path.read_text(), filename=str(path))


def _top(name: str | None) -> str:
    return (name or "").split(".")[0]


@pytest.mark.parametrize("where", ["pendata", "operators", "policies", "scripts"])
def test_no_package_reads_another_packages_private_names(where):
    bad = []
    for path, tree in _modules(where):
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and _top(node.module) in PACKAGES \
                    and _top(node.module) != where:
                bad += [f"{path.name}: from {node.module} import {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.endswith("__")]
            if isinstance(node, ast.Attribute) and node.attr == "_b" and where != "pendata":
                bad.append(f"{path.name}:{node.lineno}: ._b")
    assert not bad, bad


def test_the_layers_point_one_way():
    allowed = {"pendata": set(), "operators": {"pendata"}, "policies": {"pendata", "operators"}}
    for pkg, ok in allowed.items():
        for path, tree in _modules(pkg):
            for node in ast.walk(tree):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
                for n in names:
                    top = _top(n)
                    assert top not in PACKAGES or top == pkg or top in ok, f"{path}: {pkg} imports {n}"


def test_the_deviation_encoding_is_one_definition_for_numpy_and_torch():
    rng = np.random.default_rng(0)
    base = rng.uniform(1, 100, (5, 7))
    a = rng.uniform(-1, 1, (5, 6))
    u = deviation_inputs(base, a)
    assert u.shape == (5, 7) and np.array_equal(u[:, 6], base[:, 6])
    assert np.allclose(u[:, :6], base[:, :6] * (1 + DEVIATION * a), rtol=1e-15)
    at = torch.tensor(a, requires_grad=True)
    ut = deviation_inputs(torch.tensor(base), at)
    assert torch.equal(ut.detach(), torch.from_numpy(u))           # bit for bit
    ut.sum().backward()
    assert torch.allclose(at.grad, torch.tensor(base[:, :6] * DEVIATION))
    # one recipe row for many batches broadcasts alike
    assert np.array_equal(deviation_inputs(base[0], a), deviation_inputs(np.tile(base[0], (5, 1)), a))
    assert torch.equal(deviation_inputs(torch.tensor(base[0]), torch.tensor(a)),
                       torch.from_numpy(deviation_inputs(base[0], a)))
    assert ENV_ACTIONS == INPUTS[:6] and INPUTS[6] == "Fpaa"


def test_the_env_public_view_is_what_the_engine_holds():
    from pendata.sim import Engine, Recipe

    env = PenSimVectorEnv(2, obs="oracle")
    env.reset(seed=[11, 12])
    a = np.full((2, 6), 0.5, np.float32)
    for _ in range(3):
        env.step(a)
    assert env.k == 3 and env.t_h == pytest.approx(0.6) and env.dt_h == pytest.approx(0.2) and not env.done
    assert env.num_batches == 2 and list(env.seeds) == [11, 12] and env.n_steps == 1150
    assert env.recipe.shape == (1150, 7) and np.array_equal(env.recipe, Recipe().table(0.2, 1150))
    assert env.rows.shape == (2, len(ROW_NAMES)) and env.obs_names[0] == "t_h"
    eng = Engine()
    eng.reset([11, 12])
    for k in range(3):
        rows = eng.step(deviation_inputs(env.recipe[k], a.astype(np.float64)))
    assert np.array_equal(rows, env.rows)                              # the mapping is the env's own
    twin = env.clone_plant(3, batch=1)
    nxt = twin.step(np.tile(deviation_inputs(env.recipe[3], np.zeros(6)), (3, 1)))
    env.step(np.zeros((2, 6), np.float32))
    assert np.array_equal(nxt[0], env.rows[1]) and np.array_equal(nxt[2], env.rows[1])
    single = PenSimEnv(obs="online")
    single.reset(seed=11)
    assert single.obs_names == env.obs_names[:len(single.obs_names)] and single.k == 0


def test_every_policy_keeps_the_protocol(tmp_path):
    from operators import load_pretrained
    from policies.base import Policy
    from policies.baselines import ConstantPolicy, LearnedMPCPolicy, MPCPolicy, RecipePolicy

    pols = [RecipePolicy(), ConstantPolicy({"Fs": 1.0}), MPCPolicy(),
            LearnedMPCPolicy(load_pretrained("mlp-pensim-v1"))]
    for p in pols:
        assert isinstance(p, Policy) and isinstance(p.name, str) and p.model_steps == 0
        assert p.obs is None


def test_every_cli_option_has_help_that_names_its_default():
    import operators.cli
    import policies.cli
    from pendata.cli import build_parser

    def walk(p, path):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    yield from walk(sp, path + [name])
            elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
                yield path, a, p

    missing = []
    for prog, make in (("pendata", build_parser), ("operators", operators.cli.build_parser),
                       ("policies", policies.cli.build_parser)):
        for path, a, parser in walk(make(), [prog]):
            where = " ".join(path) + " " + (a.option_strings[0] if a.option_strings else a.dest)
            if not a.help:
                missing.append(f"{where}: no help")
                continue
            shown = parser.formatter_class("x")._get_help_string(a) % {"default": a.default}
            if a.option_strings and a.default not in (None, False, [], argparse.SUPPRESS) \
                    and "default" not in shown.lower():
                missing.append(f"{where}: default not shown")
    assert not missing, missing


def test_the_zoo_resolves_each_kind_and_refuses_the_other(tmp_path):
    import operators
    import policies
    from operators.base import ModelError
    from operators.zoo import POLICY, WORLD_MODEL, kind_of, published, zoo_root
    from policies.networks import PolicyError

    assert {"fno-pensim-v1", "mlp-pensim-v1", "lstm-pensim-v1"} <= set(published(WORLD_MODEL))
    assert not set(published(WORLD_MODEL)) & set(published(POLICY))
    for name in published():
        card = (zoo_root() / name / "README.md").read_text()
        assert card.startswith("---\n") and "model-index:" in card.split("\n---\n")[0], name
        assert f'kind: "{kind_of(zoo_root() / name)}"' in card, name
    with pytest.raises(PolicyError, match="is a world-model, not a policy: load it with operators.load_pretrained"):
        policies.load_pretrained("fno-pensim-v1")
    with pytest.raises(ModelError, match="neither a checkpoint folder nor a zoo world-model"):
        operators.load_pretrained("no-such-model")
    fake = tmp_path / "agent"
    fake.mkdir()
    (fake / "config.json").write_text(json.dumps({"algo": "td3"}))
    with pytest.raises(ModelError, match="is a policy, not a world-model: load it with policies.load_pretrained"):
        operators.load_pretrained(fake)


#: a fractional update rate, so that the carried-over update debt is part of what must resume exactly;
#: narrow networks keep the four runs cheap
RESUME = dict(envs=1, start_steps=200, eval_seeds=(101,), buffer=5000, updates_per_step=0.25)


def test_a_resumed_run_continues_bit_for_bit(tmp_path):
    """Stopped mid-episode and resumed across the episode's end; interrupted after one episode and resumed."""
    from policies.td3 import TD3Config
    from policies.train import AgentConfig, resume_folder, train_agent

    run = dict(RESUME, td3=TD3Config(hidden=64))
    quiet = lambda s: None
    _, rb = train_agent(AgentConfig(steps=1600, **run), tmp_path / "B", log=quiet)
    train_agent(AgentConfig(steps=800, **run), tmp_path / "A", log=quiet)
    _, ra = train_agent(AgentConfig(steps=1600, **run), tmp_path / "A", log=quiet, resume=True)

    def stop(line):
        if line.startswith("episode 1"):
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train_agent(AgentConfig(steps=1600, **run), tmp_path / "C", log=stop)
    assert not (tmp_path / "C").exists() and (resume_folder(tmp_path / "C") / "state.json").is_file()
    with pytest.raises(ValueError, match="--resume"):
        train_agent(AgentConfig(steps=1600, **run), tmp_path / "C", log=quiet)
    _, rc = train_agent(AgentConfig(steps=1600, **run), tmp_path / "C", log=quiet, resume=True)
    assert not resume_folder(tmp_path / "C").exists()
    weights = {n: (tmp_path / n / "model.safetensors").read_bytes() for n in "ABC"}
    assert weights["A"] == weights["B"] == weights["C"]
    for r in (ra, rc):
        assert r["updates"] == rb["updates"] and r["episode_mean_yield_kg"] == rb["episode_mean_yield_kg"]
        assert r["eval_yield_kg"] == rb["eval_yield_kg"]
    with pytest.raises(ValueError, match="other settings"):
        train_agent(AgentConfig(steps=3000, **{**run, "seed": 1}), tmp_path / "A", log=quiet, resume=True)


def test_operators_train_with_no_flags_uses_the_default_dataset(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PENDATA_HOME"}
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], capture_output=True, text=True, cwd=tmp_path, env=env)
    r = run("operators.cli", "train", "mlp", "--epochs", "1")
    assert r.returncode == 2 and "pendata generate --batches 100" in r.stderr and "Traceback" not in r.stderr
    r = run("pendata.cli", "generate", "--batches", "10", "--quiet")
    assert r.returncode == 0, r.stderr
    r = run("operators.cli", "train", "mlp", "--epochs", "1", "--samples-per-epoch", "256", "--rollout-steps", "1",
            "--hyper", "hidden=8", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"checkpoint: {(tmp_path / 'mlp-model').resolve()}" in r.stdout
    written = json.loads((tmp_path / "mlp-model" / "config.json").read_text())
    assert written["dataset"]["id"] == "pensim/indpensim-v1"
