"""World-model ensembles: one folder, one model, the members' mean and spread, members evaluated together."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from operators import History, ModelError, load, load_pretrained
from operators.card import write_model_card
from operators.data import load_trajectories
from operators.ensemble import Ensemble
from operators.evaluate import benchmark, coverage, member_full_rollouts, n_history, spread_calibration
from operators.pairs import PULSES
from operators.registry import FAMILIES, MODELS
from operators.train import TrainConfig, train, train_ensemble
from pendata.generate import GenerateConfig, generate

from .inprocess import run_main

FAMS = sorted(FAMILIES)
#: the ensembles the tests build: each family with its defaults, and the LSTM that carries its memory
#: through a rollout (``operators.lstm``'s stateful option)
VARIANTS = {**{f: (f, ()) for f in FAMS}, "lstm-stateful": ("lstm", (("stateful", 1),))}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return generate(GenerateConfig(batches=10, split=(0.6, 0.2, 0.2)), tmp_path_factory.mktemp("ens")).path


def _small(family, **kw):
    return TrainConfig(family=family, epochs=2, samples_per_epoch=512, val_samples=256, rollout_steps=2,
                       batch_size=128, threads=1, **kw)


@pytest.fixture(scope="module")
def ensembles(data):
    return {v: train_ensemble(data, _small(f, hyper=hp), members=3, log=lambda s: None)
            for v, (f, hp) in VARIANTS.items()}


def _history(model, batch=4):
    n = model.config.n_history
    g = torch.Generator().manual_seed(3)
    return History(torch.randn(batch, n, model.n_states, generator=g).abs() * model.state_std + model.state_mean,
                   torch.randn(batch, n, len(model.config.actions), generator=g).abs() * model.action_std
                   + model.action_mean,
                   torch.arange(n, dtype=torch.float32).repeat(batch, 1) * 0.2 + 20.0)


def _future(model, batch=4, steps=6):
    g = torch.Generator().manual_seed(4)
    return (torch.randn(batch, steps, len(model.config.actions), generator=g).abs() * model.action_std
            + model.action_mean), torch.full((batch, steps), 0.2)


def test_the_ensemble_is_a_loadable_kind():
    assert MODELS["ensemble"] is Ensemble and "ensemble" not in FAMILIES


@pytest.mark.parametrize("family", VARIANTS)
def test_members_are_the_seeds_and_the_mean_is_the_members_mean(ensembles, family):
    ens, record = ensembles[family]
    assert ens.k == 3 and ens.member_family == VARIANTS[family][0] and len(record["members"]) == 3
    assert ens.stateful == (family == "lstm-stateful")
    assert [ens.config.hyper[f"seed.{k}"] for k in range(3)] == [0, 1, 2]
    h = _history(ens)
    dt = torch.full((4,), 0.2)
    with torch.no_grad():
        each = ens.member_forward(h, dt)
        assert each.shape == (3, 4, ens.n_states)
        assert torch.equal(ens(h, dt), each.mean(dim=0))
        stepped, memory = ens.member_advance(h, dt)
        assert torch.equal(stepped, each) and (memory is None) != ens.stateful
        if ens.stateful:                          # each member's (h, c) after the window's last point
            assert len(memory) == 3 and all(len(m) == 2 for m in memory)
            # the members read the points before the window's last at the start (LSTM.start), each once
            roll = ens.start(h)
            assert len(roll.memory) == 3
            nxt, after = ens.step(roll, h.actions[:, -1], dt)
            torch.testing.assert_close(nxt, ens(h, dt), rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(after.memory[1][0], memory[1][0], rtol=1e-5, atol=1e-5)
        # every member evaluated together is that member evaluated alone
        for k, m in enumerate(ens.members):
            torch.testing.assert_close(each[k], m(h, dt), rtol=1e-5, atol=1e-4)
        fut, dts = _future(ens)
        rolls = ens.member_rollouts(h, fut, dts)
        assert rolls.shape == (3, 4, 6, ens.n_states)
        assert torch.equal(ens.rollout(h, fut, dts), rolls.mean(dim=0))
        for k, m in enumerate(ens.members):
            torch.testing.assert_close(rolls[k], m.rollout(h, fut, dts), rtol=1e-5, atol=1e-3)
        assert not torch.equal(rolls[0], rolls[1])             # the seeds differ
        # with the PAA loop as feedback every member's feed follows its own PAA, as that member's own rollout
        from operators.surrogate import PaaLoop

        h.t[:] += 10.0                                           # past 10 h: the loop is on
        looped = ens.member_rollouts(h, fut, dts, PaaLoop.for_model(ens.config, h, 0.2).actions)
        for k, m in enumerate(ens.members):
            torch.testing.assert_close(looped[k], m.rollout(h, fut, dts, PaaLoop.for_model(ens.config, h, 0.2).actions),
                                       rtol=1e-5, atol=1e-3)
        assert not torch.allclose(looped, ens.member_rollouts(h, fut, dts))
        # the spread and the disagreement come from the members' standard deviation
        torch.testing.assert_close(ens.spread(rolls), rolls.std(dim=0) * ens.spread_scale)
        assert ens.disagreement(rolls).shape == (4, 6)


@pytest.mark.parametrize("family", VARIANTS)
def test_an_ensemble_saves_and_loads_bit_identically(ensembles, family, tmp_path):
    ens, _ = ensembles[family]
    ens.save(tmp_path / "e")
    back = load(tmp_path / "e")
    assert isinstance(back, Ensemble) and back.config == ens.config
    a, b = ens.state_dict(), back.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    h = _history(ens)
    fut, dts = _future(ens)
    with torch.no_grad():
        assert torch.equal(back.member_rollouts(h, fut, dts), ens.member_rollouts(h, fut, dts))
    assert torch.equal(back.spread_scale, ens.spread_scale)
    frozen = load_pretrained(tmp_path / "e")
    assert not any(p.requires_grad for p in frozen.parameters())


@pytest.mark.parametrize("family", VARIANTS)
def test_ensemble_rollouts_are_differentiable_in_the_actions(ensembles, family):
    ens, _ = ensembles[family]
    h = _history(ens)
    fut, dts = _future(ens)
    fut = fut.clone().requires_grad_(True)
    ens.rollout(h, fut, dts)[..., ens.config.states.index("P")].sum().backward()
    g = fut.grad.clone()
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # the mean's gradient is the mean of the members' gradients
    total = torch.zeros_like(g)
    for m in ens.members:
        f = fut.detach().clone().requires_grad_(True)
        m.rollout(h, f, dts)[..., ens.config.states.index("P")].sum().backward()
        total += f.grad
    torch.testing.assert_close(g, total / ens.k, rtol=1e-3, atol=1e-5)


def test_frozen_ensembles_reuse_their_stacked_weights_and_see_new_ones(ensembles):
    ens, _ = ensembles["mlp"]
    h, dt = _history(ens), torch.full((4,), 0.2)
    with torch.no_grad():
        before = ens(h, dt)
        ens.members[1].net[0].bias.add_(1.0)          # an in-place change invalidates the stacked copy
        after = ens(h, dt)
        ens.members[1].net[0].bias.sub_(1.0)
    assert not torch.equal(before, after)


def test_bootstrap_members_train_on_their_own_resample(data, ensembles):
    boot, _ = train_ensemble(data, _small("mlp"), members=2, bootstrap=True, log=lambda s: None)
    plain = ensembles["mlp"][0]
    assert boot.config.hyper["bootstrap"] is True
    assert not torch.equal(boot.members[0].net[0].weight, plain.members[0].net[0].weight)
    # the statistics are the whole training split's, as the plain members' are
    assert boot.config.stats == plain.config.stats
    with pytest.raises(ModelError, match="sample_batches"):
        train(data, _small("mlp"), log=lambda s: None, sample_batches=np.array([99]))


def test_spread_calibration_holds_95_percent_where_it_was_fitted(data, ensembles):
    ens, _ = ensembles["fno"]
    va = load_trajectories(data, "validation")
    scale = spread_calibration(ens, va)
    pred = member_full_rollouts(ens, va)
    cov = coverage(pred, va, n_history(ens, va), ens.config.states, scale)["full"]
    for c in ("X", "P", "V"):
        assert abs(cov[c] - 0.9545) < 0.01
    raw = coverage(pred, va, n_history(ens, va), ens.config.states)["full"]
    # a factor above 1 widens, below 1 narrows
    for c, s in zip(ens.config.states, scale):
        assert (cov[c] >= raw[c]) == (s >= 1) or cov[c] == raw[c]
    # whole-batch rollouts closed on the members' own PAA: each member's feed its own loop's, the mean the model's
    from operators.evaluate import full_rollouts

    looped = member_full_rollouts(ens, va, loop=True)
    assert looped.shape == pred.shape and not np.allclose(looped, pred)
    np.testing.assert_allclose(looped.mean(axis=0), full_rollouts(ens, va, loop=True), rtol=1e-5, atol=1e-4)


def test_benchmark_reports_each_member_and_the_coverage(data, ensembles):
    ens, _ = ensembles["mlp"]
    rec = benchmark(ens, load_trajectories(data, "test"), "e", timing=False)
    e = rec["ensemble"]
    assert len(e["members"]) == 3 and set(e["coverage"]) == {"1h", "10h", "full"}
    assert all(0 <= v <= 1 for v in e["coverage"]["full"].values())
    assert rec["family"] == "ensemble" and rec["params"] == 3 * ens.members[0].n_params()


def test_members_trained_in_worker_processes_are_the_sequential_members(data, ensembles):
    seq, seq_record = ensembles["fno"]
    par, record = train_ensemble(data, _small("fno"), members=3, workers=2, log=lambda s: None)
    assert [m.config.training["seed"] for m in par.members] == [0, 1, 2]
    for a, b in zip(seq.members, par.members):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert record["spread_scale"] == seq_record["spread_scale"]
    assert [r["epochs_run"] for r in record["members"]] == [r["epochs_run"] for r in seq_record["members"]]


@pytest.mark.parametrize("workers", [0, 65, 1.5, True])
def test_a_bad_worker_count_is_refused(data, workers):
    with pytest.raises(ModelError, match="workers"):
        train_ensemble(data, _small("mlp"), members=2, workers=workers, log=lambda s: None)


def test_a_config_with_a_bad_ensemble_is_refused(ensembles, tmp_path):
    ens, _ = ensembles["mlp"]
    ens.save(tmp_path / "e")
    cfg = json.loads((tmp_path / "e" / "config.json").read_text())
    for key, value, msg in (("members", 4, "seed.3"), ("family", "gru", "member family"),
                            ("spread_scale.P", -1.0, "spread_scale")):
        bad = json.loads(json.dumps(cfg))
        bad["hyper"][key] = value
        (tmp_path / "e" / "config.json").write_text(json.dumps(bad))
        with pytest.raises(ModelError, match=msg):
            load(tmp_path / "e")


def run(*args):
    return subprocess.run([sys.executable, "-m", "operators.cli", *args], capture_output=True, text=True)


def test_cli_trains_an_ensemble_into_one_folder_and_benchmarks_it(data, tmp_path):
    out = tmp_path / "ens"
    r = run("train", "mlp", "--dataset", str(data), "--epochs", "1", "--samples-per-epoch", "256",
            "--rollout-steps", "2", "--members", "2", "--threads", "1", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "ensemble of 2 mlp" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "config.json", "metrics.json", "model.safetensors"]
    card = (out / "README.md").read_text()
    assert "An ensemble of 2 MLP world models" in card and "coverage" in card.lower()
    assert isinstance(load(out), Ensemble)
    m = json.loads((out / "metrics.json").read_text())      # the card rewritten from disk is the same card
    write_model_card(out, load(out), m["record"], m["metrics"], transfer=m.get("transfer"),
                     references=m.get("references"))
    assert (out / "README.md").read_text() == card
    r = run("benchmark", "--dataset", str(data), "--models", str(out), "--no-timing")
    assert r.returncode == 0, r.stderr
    assert "member 1" in r.stdout and "coverage" in r.stdout


@pytest.mark.parametrize("args,msg", [(["--members", "0"], "--members"), (["--bootstrap"], "--bootstrap"),
                                      (["--members", "2", "--workers", "0"], "--workers")])
def test_cli_refuses_bad_ensemble_flags(data, tmp_path, args, msg):
    out = tmp_path / "bad"
    r = run_main("operators.cli", "train", "mlp", "--dataset", str(data), "--epochs", "1", "--out", str(out), *args)
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("name,family", [("fno-pensim-v2", "fno"), ("mlp-pensim-v2", "mlp"), ("fno-pensim-v3", "fno"),
                                         ("fno-pensim-v4", "fno")])
def test_the_published_ensembles_load_as_one_model_and_predict(name, family, data):
    from operators.evaluate import one_step
    from operators.zoo import zoo_root

    folder = zoo_root() / name
    assert sum(p.stat().st_size for p in folder.iterdir()) < 10e6
    ens = load_pretrained(name)
    assert isinstance(ens, Ensemble) and ens.k == 5 and ens.member_family == family
    assert ens.config.dataset["id"] == "pensim/indpensim-excite-env-v1"
    assert [ens.config.hyper[f"seed.{k}"] for k in range(5)] == list(range(5))
    pulses = {k: ens.config.training.get(k) for k in PULSES}
    if name.endswith("v2"):
        assert not pulses["response_pairs"]
    else:                               # the pulse pairs; v3 was trained before the event limit (events kept)
        assert pulses == ({**PULSES, "pair_event_limit": None} if name.endswith("v3") else PULSES)
    metrics = json.loads((folder / "metrics.json").read_text())["metrics"]
    card = (folder / "README.md").read_text()
    full = metrics["rollout_nrmse"]["full"]
    assert f"| ensemble (mean) | {full['X']:.4f} | {full['P']:.4f} |" in card
    assert f"{metrics['ensemble']['coverage']['full']['P']:.3f}" in card
    err = one_step(ens, load_trajectories(data, "test"))
    assert max(err[c] for c in ("X", "P", "V")) < 0.01, err


def test_fno_pensim_v9_is_v8s_members_trained_on_with_held_moves(data):
    """fno-pensim-v9: each member started from fno-pensim-v8's member of its seed (the weights' fingerprint
    recorded), trained as it was plus 3 epochs at 5e-4 with held-move pairs over 250 steps; it predicts."""
    from operators.data import load_for_model
    from operators.evaluate import one_step
    from operators.train import weights_fingerprint
    from operators.zoo import zoo_root

    v9, v8 = load_pretrained("fno-pensim-v9"), load_pretrained("fno-pensim-v8")
    assert v9.k == 5 and v9.config.dataset == v8.config.dataset and v9.config.stats == v8.config.stats
    record = json.loads((zoo_root() / "fno-pensim-v9" / "metrics.json").read_text())["record"]
    more = {"init": "fno-pensim-v8", "epochs": 3, "lr": 5e-4, "hold_steps": 250, "hold_event_limit": 20.0}
    for k, (a, b) in enumerate(zip(v9.members, v8.members)):
        assert a.config.training == {**b.config.training, **more}
        assert record["members"][k]["init_weights"] == weights_fingerprint(b)
        assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    err = one_step(v9, load_for_model(data, "test", v9.config))
    assert max(err[c] for c in ("X", "P", "V")) < 0.01, err


@pytest.mark.parametrize("name,fno", [("lstm-pensim-v2", "fno-pensim-v6"), ("lstm-pensim-v3", "fno-pensim-v7")])
def test_the_published_lstm_ensembles_are_the_fnos_training_with_stateful_members(data, name, fno):
    from operators.data import load_for_model
    from operators.evaluate import one_step

    ens, v6 = load_pretrained(name), load_pretrained(fno)
    assert ens.k == 5 and ens.member_family == "lstm" and ens.stateful and all(m.stateful == 1 for m in ens.members)
    assert ens.config.hyper["member.stateful"] == 1 and ens.config.dataset == v6.config.dataset
    assert ({k: v for k, v in ens.config.training.items() if k not in ("family", "hyper")}
            == {k: v for k, v in v6.config.training.items() if k not in ("family", "hyper")})
    assert "Fpaa" in ens.config.states and "Fpaa" not in ens.config.actions      # the feed predicted, not read
    te = load_for_model(data, "test", ens.config)
    err = one_step(ens, te)
    assert max(err[c] for c in ("X", "P", "V")) < 0.01, err
    # each member carries its own memory through the ensemble's rollout: the members' own rollouts
    h = _history(ens)
    fut, dts = _future(ens)
    with torch.no_grad():
        rolls = ens.member_rollouts(h, fut, dts)
        for k in (0, 4):
            torch.testing.assert_close(rolls[k], ens.members[k].rollout(h, fut, dts), rtol=1e-5, atol=1e-3)
