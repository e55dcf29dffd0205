"""pendata.parallel: independent jobs here or as Ray tasks, with the same results; the scripts' jobs through it.

Ray is in the test extra, so these run on every fresh install and in CI (not skipped)."""
import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import ray

from pendata.parallel import BackendError, check_backend, ray_map, run_jobs, set_threads

from .inprocess import run_main

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module (run_jobs and ray_map join a running one)."""
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    yield
    ray.shutdown()


def test_a_jobs_threads_are_torchs_and_the_simulator_kernels_together():
    """set_threads gives torch and the numba kernels the same count (the kernels capped at numba's maximum, at
    least 1), so no OpenMP worker of the kernels spins beside a one-thread job; the plant's steps are the same."""
    import numba
    import torch

    from pendata.env import PenSimVectorEnv

    before = torch.get_num_threads(), numba.get_num_threads()
    top = numba.config.NUMBA_NUM_THREADS

    def steps():
        env = PenSimVectorEnv(2, obs="estimated")
        env.reset(seed=[3, 4])
        return np.stack([env.step(np.zeros((2, 6), np.float32))[0] for _ in range(3)])

    try:
        set_threads(1)
        assert (torch.get_num_threads(), numba.get_num_threads()) == (1, 1)
        one = steps()
        set_threads(0)
        assert (torch.get_num_threads(), numba.get_num_threads()) == (1, 1)
        set_threads(top + 3)
        assert (torch.get_num_threads(), numba.get_num_threads()) == (top + 3, top)
        np.testing.assert_array_equal(steps(), one)
        set_threads(1, kernels=top)                       # a job alone: its kernels on every CPU, torch on one
        assert (torch.get_num_threads(), numba.get_num_threads()) == (1, top)
        set_threads(2, kernels=0)
        assert (torch.get_num_threads(), numba.get_num_threads()) == (2, 1)
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])


def _job(a, b, shared):
    return {"sum": a + b, "shared_len": len(shared), "id": shared["tag"]}


def test_check_backend_refuses_in_one_line():
    check_backend("local")
    check_backend("ray")
    for backend, address, msg in (("dask", None, "unknown backend 'dask'"),
                                  ("local", "127.0.0.1:6379", "needs --backend ray")):
        with pytest.raises(BackendError, match=msg) as exc:
            check_backend(backend, address)
        assert "\n" not in str(exc.value)


def test_run_jobs_gives_the_local_results_in_order(ray_instance):
    shared = {"tag": "x", "payload": list(range(1000))}
    calls = [(i, 10 * i, shared) for i in range(7)]
    local = run_jobs(_job, calls, "local")
    assert local == [{"sum": 11 * i, "shared_len": 2, "id": "x"} for i in range(7)]
    assert run_jobs(_job, calls, "ray") == local
    # ray_map yields every index once, whatever the order tasks finish in, and at most `limit` are in flight
    got = dict(ray_map(_job, calls, limit=2))
    assert sorted(got) == list(range(7)) and [got[i] for i in range(7)] == local


def _fail(x):
    raise ValueError(f"bad {x}")


def test_a_failing_task_raises_here(ray_instance):
    with pytest.raises(Exception, match="bad 3"):
        run_jobs(_fail, [(3,)], "ray")


def _script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_script", REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_an_agents_run_as_a_ray_task_is_the_local_run(ray_instance, tmp_path):
    """scripts/agents.py's (method, seed) job: trained and evaluated as a Ray task it writes the same weights
    and evaluation as in this process (only wall times differ)."""
    agents = _script("agents")
    cfg = agents.method_configs(1, 1, 0.25, (101,), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim", None)["td3"]
    cfg = replace(cfg, steps=400, start_steps=200)
    calls = lambda work: [("method", "td3", cfg, work, [101])]
    (local,) = run_jobs(agents.job, calls(tmp_path / "local"), "local")
    (remote,) = run_jobs(agents.job, calls(tmp_path / "ray"), "ray")
    folders = [agents.run_folder(tmp_path / w, "td3", cfg) for w in ("local", "ray")]
    weights = [(f / "model.safetensors").read_bytes() for f in folders]
    assert weights[0] == weights[1]
    assert local["updates"] == remote["updates"] > 0
    strip = lambda r: json.dumps({k: v for k, v in r.items() if k not in ("job_seconds", "train_seconds", "eval")}
                                 | {"eval": {k: v for k, v in r["eval"].items() if k != "seconds_per_batch"}},
                                 sort_keys=True)
    assert strip(local) == strip(remote)


def test_a_cached_run_other_code_trained_is_trained_again_unless_kept(tmp_path):
    """scripts/agents.py's cache: a run records the code that trained it; one cached under other code (or none
    recorded) is trained again and what was cached beside it dropped; ``keep_stale`` reads it back as it is."""
    from policies.train import code_fingerprint

    agents = _script("agents")
    cfg = agents.method_configs(1, 1, 0.25, (101,), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim", None)["td3"]
    cfg = replace(cfg, steps=400, start_steps=200)
    rec = agents.run("td3", cfg, tmp_path, print)
    assert rec["code"] == code_fingerprint() and len(code_fingerprint()) == 16
    folder = agents.run_folder(tmp_path, "td3", cfg)
    assert f"code `{code_fingerprint()}`" in (folder / "README.md").read_text()
    conf = json.loads((folder / "config.json").read_text())
    conf["training"]["record"]["code"] = "older"
    (folder / "config.json").write_text(json.dumps(conf))
    beside = agents._beside(folder, "eval")
    beside.write_text("{}")
    assert agents.run("td3", cfg, tmp_path, print, keep_stale=True)["code"] == "older" and beside.is_file()
    said = []
    again = agents.run("td3", cfg, tmp_path, said.append)
    assert again["code"] == code_fingerprint() and not beside.exists()
    assert "cached under code older" in said[0] and again["updates"] == rec["updates"]
    assert (folder / "model.safetensors").is_file()


def test_an_interrupted_comparison_run_continues_where_it_stopped(tmp_path):
    """scripts/agents.py's run interrupted after its first episode: the next invocation resumes it (no "--resume"
    error) and ends with the weights of a run never stopped."""
    from policies.train import resume_folder

    agents = _script("agents")
    cfg = agents.method_configs(2, 1, 0.25, (101,), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim", None)["td3"]
    cfg = replace(cfg, steps=1600, start_steps=200, td3=replace(cfg.td3, hidden=64))

    def stop(line):
        if "] episode 1" in line:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        agents.run("td3", cfg, tmp_path / "a", stop)
    assert (resume_folder(agents.run_folder(tmp_path / "a", "td3", cfg)) / "state.json").is_file()
    resumed = agents.run("td3", cfg, tmp_path / "a", print)
    whole = agents.run("td3", cfg, tmp_path / "b", print)
    assert resumed["updates"] == whole["updates"] and resumed["eval_yield_kg"] == whole["eval_yield_kg"]
    assert [(agents.run_folder(tmp_path / w, "td3", cfg) / "model.safetensors").read_bytes() for w in "ab"] == \
        [(agents.run_folder(tmp_path / "b", "td3", cfg) / "model.safetensors").read_bytes()] * 2
    assert not resume_folder(agents.run_folder(tmp_path / "a", "td3", cfg)).exists()


def test_the_comparison_gives_the_offline_methods_d3rlpys_cql_on_request():
    """--cql-settings d3rlpy: cql and cql-td3 get policies.cql.D3RLPY (the Gaussian actor, its own gamma and
    rates); every other method keeps the comparison's settings, and ours stays the default."""
    from policies.cql import D3RLPY

    agents = _script("agents")
    args = (2, 1, 0.25, (101,), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim", None, {"updates": 7})
    ours = agents.method_configs(*args)
    theirs = agents.method_configs(*args, cql_settings="d3rlpy")
    for m in ("cql", "cql-td3", "combo"):
        c = theirs[m]
        assert c.cql.actor == "gaussian" and c.cql.target_gap == D3RLPY[1]["target_gap"] and c.cql.updates == 7
        assert (c.td3.gamma, c.td3.lr_actor, c.td3.policy_delay) == (0.99, 1e-4, 1)
        assert ours[m].cql.actor == "deterministic" and ours[m].td3.gamma == agents.GAMMA
    # combo is cql with the world model (and the hybrids' observation set)
    assert replace(theirs["combo"], obs="online", cql=replace(theirs["combo"].cql, model=None)) == theirs["cql"]
    assert all(theirs[m] == ours[m] for m in ours if m not in ("cql", "cql-td3", "combo"))
    with pytest.raises(ValueError, match="cql settings"):
        agents.method_configs(*args, cql_settings="corl")


def test_the_three_hybrids_differ_only_in_their_world_model():
    """hybrid-fno, hybrid-mlp and hybrid-lstm are like for like: one config but the world model each family's
    flag names (--world-fno / --world-mlp / --world-lstm), so a paired difference between them is the family's."""
    agents = _script("agents")
    args = agents.parser().parse_args(["--world-fno", "fno-pensim-v7", "--world-mlp", "mlp-pensim-v2",
                                       "--world-lstm", "lstm-pensim-v2"])
    cfgs = agents.configs_from_args(args, [101, 102])
    models = {m: cfgs[m].hybrid.model for m in ("hybrid-fno", "hybrid-mlp", "hybrid-lstm")}
    assert models == {"hybrid-fno": "fno-pensim-v7", "hybrid-mlp": "mlp-pensim-v2", "hybrid-lstm": "lstm-pensim-v2"}
    for m in ("hybrid-mlp", "hybrid-lstm"):
        assert replace(cfgs[m], hybrid=replace(cfgs[m].hybrid, model="fno-pensim-v7")) == cfgs["hybrid-fno"]
    assert agents.configs_from_args(agents.parser().parse_args([]), [101])["hybrid-lstm"].hybrid.model == \
        "lstm-pensim-v3"


@pytest.mark.parametrize("script", ["agents", "compare_families"])
def test_the_scripts_refuse_a_bad_backend_in_one_line(script):
    for args, msg in ((["--backend", "dask"], "invalid choice: 'dask'"),
                      (["--address", "127.0.0.1:6379"], "needs --backend ray")):
        r = run_main(str(REPO / "scripts" / f"{script}.py"), *args)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr



def test_the_comparison_checks_the_targets_and_pairs_the_equations_from_the_runs(tmp_path):
    """scripts/agents.py's analysis on synthetic runs: the targets (first batch against the recipe, final gain
    against the perfect-model MPC, TD3's final gain within half its batches) and the equations' paired
    differences come out of the records, and the README states them."""
    agents = _script("agents")
    envs, n = 2, 4
    rec_train, mpc_train = [3500.0] * n, [3700.0] * n

    def record(curve, final):
        per = [{"yield_kg": y} for y in final]
        return {"batch_yields_kg": [curve[i:i + envs] for i in range(0, n, envs)], "train_seconds": 1.0,
                "updates": 10, "eval": {"per_batch": per,
                                        "summary": {"yield_kg": {"mean": float(sum(final) / len(final))}}}}

    recipe_eval = [3500.0, 3520.0, 3540.0]
    refs = {"train": {"recipe": rec_train, "mpc": mpc_train},
            "eval": {"recipe": {"summary": {"yield_kg": {"mean": 3520.0}}},
                     "mpc": {"summary": {"yield_kg": {"mean": 3720.0}}}}}
    methods = {
        # TD3: below the recipe first, +100 kg final on held-out seeds, in 4 plant batches
        "td3": [record([3450, 3450, 3600, 3600], [y + 100 for y in recipe_eval])] * 2,
        # the warmed-up equations: TD3's final gain in its first episode (2 plant batches); +210 kg final
        "hybrid-equations-warmup": [record([3620, 3600, 3700, 3700], [y + 210 for y in recipe_eval])] * 2,
        "hybrid-equations": [record([3400, 3400, 3500, 3500], [y + 190 for y in recipe_eval])] * 2,
    }
    # the warmed-up hybrid kept its warm-up actor on one seed (the last actor gave +50 kg there), its last on the other
    sel = {"snapshots": ["start", "warm-up", "episode 0", "episode 1"], "seconds": 1.0}
    methods["hybrid-equations-warmup"] = [
        {**methods["hybrid-equations-warmup"][0], "selection": {**sel, "gain_kg": [0.0, 250.0, 240.0, -20.0],
                                                                "chosen": "warm-up", "last_eval_yield_kg": 3570.0}},
        {**methods["hybrid-equations-warmup"][1], "selection": {**sel, "gain_kg": [0.0, 100.0, 150.0, 200.0],
                                                                "chosen": "episode 1", "last_eval_yield_kg": 3730.0}}]
    # cql: no plant batch; per held-out seed +30, -10, +40 kg over the recipe on one training seed, +10 more on the other
    refs["eval"]["recipe"]["per_batch"] = [{"yield_kg": y} for y in recipe_eval]
    methods["cql"] = [{"train_seconds": 1.0, "updates": 10, "eval": {
        "per_batch": [{"yield_kg": y + d + extra} for y, d in zip(recipe_eval, (30, -10, 40))],
        "summary": {"yield_kg": {"mean": 0.0}}}} for extra in (0, 10)]
    # COMBO's variant (a CQL method, no plant batch either): 10 kg below the recipe on every seed
    methods["combo:alpha=2.0"] = [{"train_seconds": 1.0, "updates": 10, "eval": {
        "per_batch": [{"yield_kg": y - 10} for y in recipe_eval], "summary": {"yield_kg": {"mean": 0.0}}}}]
    res = agents.analyse(methods, refs, envs)
    combo = res["offline_target"]["combo:alpha=2.0"]
    assert combo["mean_kg"] == pytest.approx(-10.0) and combo["wins"] == 0 and set(res["offline_target"]) == {
        "cql", "combo:alpha=2.0"}
    # against cql (+35, -5, +45 kg per seed over its two training seeds): -45, -5, -55
    assert combo["vs_cql"]["mean_kg"] == pytest.approx(-35.0) and combo["vs_cql"]["wins"] == 0
    assert "vs_cql" not in res["offline_target"]["cql"]
    off = res["offline_target"]["cql"]
    assert abs(off["mean_kg"] - 25.0) < 1e-9 and off["wins"] == 2 and off["n"] == 3 and off["lo_kg"] < 0 < off["hi_kg"]
    assert [round(g, 6) for g in off["per_training_seed_kg"]] == [20.0, 30.0]
    assert res["methods"]["cql"]["plant_batches"] == 0
    assert all(r != r for r in res["methods"]["cql"]["regret_kg"])       # no plant batch: no regret, not 0
    t = res["targets"]
    w = t["hybrid-equations-warmup"]
    assert w["first_gain_kg"] == 120.0 and w["final_gain_kg"] == 210.0 and w["mpc_gain_kg"] == 200.0
    assert w["batches_to_td3_final"] == [2.0, 2.0] and w["td3_plant_batches"] == 4
    assert all(b != b for b in t["hybrid-equations"]["batches_to_td3_final"])   # never within the budget
    # like with like: TD3's last online episode (+100 kg over the recipe on the training seeds) as the target
    assert w["td3_online_final_gain_kg"] == 100.0 and w["batches_to_td3_online_final"] == [2.0, 2.0]
    assert all(b != b for b in t["hybrid-equations"]["batches_to_td3_online_final"])
    # TD3 +150 kg in its last online episode: the warmed-up hybrid reaches it in its second (4 batches), while the
    # held-out target (+100 kg) stays at its first
    hi = agents.analyse({**methods, "td3": [record([3450, 3450, 3650, 3650], [y + 100 for y in recipe_eval])] * 2},
                        refs, envs)["targets"]["hybrid-equations-warmup"]
    assert hi["td3_online_final_gain_kg"] == 150.0 and hi["batches_to_td3_online_final"] == [4.0, 4.0]
    assert hi["batches_to_td3_final"] == [2.0, 2.0]
    pairs = {(p["a"], p["b"]): p for p in res["paired_hybrid_equations"]}
    assert set(pairs) == {("hybrid-equations-warmup", "hybrid-equations"), ("hybrid-equations", "td3"),
                          ("hybrid-equations-warmup", "td3")}
    assert abs(pairs[("hybrid-equations-warmup", "hybrid-equations")]["mean_kg"] - 20.0) < 1e-9
    assert pairs[("hybrid-equations", "td3")]["wins"] == 3
    # the README states the targets and the verdicts
    import types

    full = {"final_P_g_L": 27.0, "X_MAE": 6.0, "P_MAE": 15.0, "P_ITAE": 1000.0, "constraint_violations": 0.0}
    for r in refs["eval"].values():
        r["summary"].update({k: {"mean": v} for k, v in full.items()})
    for r in res["methods"].values():
        r["summary"].update(full)
    cfg = agents.method_configs(2, envs, 0.25, (101, 102, 103), "fno-pensim-v1", "mlp-pensim-v1",
                                "pensim/indpensim", None)
    names = list(methods)
    cfg["combo:alpha=2.0"] = agents.variant(cfg, "combo:alpha=2.0")
    out = {"analysis": res, "references": refs, "configs": {k: agents.asdict(cfg[k]) for k in names},
           "runs": {k: [{"train_seconds": 1.0, "code": "today"}] * 2 for k in names}, "code": "today"}
    out["runs"]["hybrid-equations"] = [{"train_seconds": 1.0, "code": "today"}, {"train_seconds": 1.0, "code": "older"}]
    # two world models rate both hybrids' policies: "a" orders them as the plant (+210 against +190 kg), "b" not
    out["ratings"] = {"models": ["a", "b"], "methods": {
        "hybrid-equations-warmup": {"a": [300.0, 250.0], "b": [50.0, 60.0]},
        "hybrid-equations": {"a": [100.0, 120.0], "b": [200.0, 100.0]}}}
    args = types.SimpleNamespace(online_batches=n, envs=envs, argv=["--methods", ",".join(names)])
    agents.write_readme(tmp_path / "README.md", out, args, {k: [0, 1] for k in names}, [101, 102, 103], {})
    text = (tmp_path / "README.md").read_text()
    assert "| hybrid-equations-warmup | +210.0 ± +0.0 | +275.0 ± +35.4 | +55.0 ± +7.1 |" in text
    # pairs within a method tie on the plant (half each): a 5 of 6, b 1 of 6
    assert ("- `a`: 83 % of pairs; best-rated hybrid-equations-warmup seed 0 (+300 kg predicted, +210 kg on the "
            "plant; the plant's best +210 kg)") in text
    assert "- `b`: 17 % of pairs; best-rated hybrid-equations seed 0 (+200 kg predicted, +190 kg" in text
    assert agents.concordance([3, 2, 1], [30, 20, 10]) == 1.0 and agents.concordance([1, 2, 3], [30, 20, 10]) == 0.0
    assert agents.cross_ratings([("td3", cfg["td3"])], [{}], tmp_path, [101]) == {"models": [], "methods": {}}
    assert "per training seed +20.0, +30.0 kg. At least the recipe: **met**." in text
    assert ("`combo:alpha=2.0` (COMBO: the same CQL with rollouts of a world model trained on the same dataset; no "
            "plant batch) against the recipe on the held-out seeds") in text and "At least the recipe: not met." in text
    assert "COMBO with world model `fno-pensim-v1`: 1,000 rollouts of 5 steps every 1,000 updates" in text
    assert "At least the recipe: not met. Against `cql`, paired the same way: -35.0 kg, 95 % [" in text
    assert "gamma 0.995 for every agent." in text
    assert ("Trained by other code than this comparison's (`today`, `policies.train.code_fingerprint`), read back "
            "from the cache or an earlier comparison: hybrid-equations seed 1 (older).") in text
    assert agents.stale_runs({"td3": [{}, {"code": "x"}]}, {"td3": [0, 1]}, "x") == {"td3": [(0, "unrecorded")]}
    assert ("| hybrid-equations-warmup | **met** (+120.0 kg) | **met** (+210.0 against +200.0 kg, 4 batches) | "
            "**met** (2 batches; TD3 +100.0 kg in 4, half 2) | **met** (2 batches; TD3 +100.0 kg in 4, half 2) |"
            ) in text
    assert "| hybrid-equations | not met (-100.0 kg) | not met (+190.0 against +200.0 kg" in text
    assert "hybrid-equations-warmup beats hybrid-equations (+20.0 kg" in text
    assert "## hybrid-fno against each method" not in text          # no hybrid-fno among the runs
    assert "| hybrid-equations-warmup | 0 | +0 / +250 / +240 / -20 | warm-up | +210.0 | +50.0 |" in text
    assert "| hybrid-equations-warmup | 1 | +0 / +100 / +150 / +200 | episode 1 | +210.0 | +210.0 |" in text
    assert "| hybrid-equations-warmup | mean | | | +210.0 ± +0.0 | +130.0 ± +113.1 |" in text
    assert "| hybrid-equations | 0 |" not in text                  # a run without selection has no row


def test_paired_differences_are_taken_over_the_training_seeds_both_methods_ran():
    """An ablation under fewer training seeds is paired with hybrid-fno on those seeds only: a seed effect is not a
    method effect. An analysis reused without per-seed yields pairs its own mean, and says it is not matched."""
    agents = _script("agents")
    envs, n = 2, 2
    refs = {"train": {"recipe": [3500.0] * n, "mpc": [3700.0] * n},
            "eval": {"recipe": {"summary": {"yield_kg": {"mean": 3500.0}}, "per_batch": [{"yield_kg": 3500.0}] * 3},
                     "mpc": {"summary": {"yield_kg": {"mean": 3700.0}}}}}

    def record(final):
        return {"batch_yields_kg": [[3500.0, 3500.0]], "train_seconds": 1.0, "updates": 1,
                "eval": {"per_batch": [{"yield_kg": y} for y in final],
                         "summary": {"yield_kg": {"mean": float(np.mean(final))}}}}

    # hybrid-fno: training seed 2 is a bad one (-300 kg); the ablation ran seeds 0 and 1 only, 10 kg below
    hyb = [record([3600.0, 3610.0, 3620.0]), record([3700.0, 3710.0, 3720.0]), record([3300.0, 3310.0, 3320.0])]
    abl = [record([3590.0, 3600.0, 3610.0]), record([3690.0, 3700.0, 3710.0])]
    seeds = {"hybrid-fno": [0, 1, 2], "ablation": [0, 1], "other": [0, 1, 2]}
    reused = {"other": {"final_yield_per_seed": [3500.0, 3510.0, 3520.0]}}
    res = agents.analyse({"hybrid-fno": hyb, "ablation": abl, "other": []}, refs, envs, reused, seeds)
    p = res["paired_vs_hybrid_fno"]["ablation"]
    assert abs(p["mean_kg"] - 10.0) < 1e-9 and p["wins"] == 3 and p["training_seeds"] == [0, 1] and p["matched"]
    assert [round(x, 9) for x in p["per_training_seed_kg"]] == [10.0, 10.0]
    assert agents._per_train_said(p) == "+10.0 / +10.0"
    # over each method's own seeds the bad seed would have turned it round: -106.7 kg
    own = np.mean([r["eval"]["per_batch"][0]["yield_kg"] for r in hyb]) - np.mean([3590.0, 3690.0])
    assert abs(own + 320 / 3) < 1e-9
    # the same seed sets: the means pair exactly, matched even without per-seed yields
    q = res["paired_vs_hybrid_fno"]["other"]
    assert q["matched"] and q["training_seeds"] == [0, 1, 2] and abs(q["mean_kg"] - 100 / 3) < 1e-6
    # a reused analysis on other seeds, without its per-seed yields: its own mean, not matched
    seeds["other"] = [0, 1, 3]
    res = agents.analyse({"hybrid-fno": hyb, "ablation": abl, "other": []}, refs, envs, reused, seeds)
    q = res["paired_vs_hybrid_fno"]["other"]
    assert not q["matched"] and q["training_seeds"] == [0, 1]
    assert agents._seeds_said(q) == "each method's own (not matched)"
    assert agents._seeds_said(res["paired_vs_hybrid_fno"]["ablation"]) == "0, 1"
    # a verdict counts only where every shared training seed agrees with the held-out interval's sign
    p = {"mean_kg": -50.0, "lo_kg": -60.0, "hi_kg": -40.0, "per_training_seed_kg": [80.0, -120.0, -110.0]}
    assert agents._how(p) == "is not told apart from"
    assert agents._said(p).endswith("the training seeds disagree: +80.0 / -120.0 / -110.0")
    assert agents._how({**p, "per_training_seed_kg": [-80.0, -120.0, -110.0]}) == "loses to"
    assert agents._how({**p, "lo_kg": 10.0, "hi_kg": 20.0, "per_training_seed_kg": [1.0]}) == "beats"


def test_the_comparisons_defaults_are_the_published_comparisons_settings():
    """``python scripts/agents.py`` with no flags plans what results/agents-v3 ran: its methods are among the
    defaults (every main method there; an ablation it did not run only in the defaults) and each has the
    same config (dataset roots aside: the published run read its datasets from a temporary root), its seeds
    the default's or the ones its recorded --method-seeds named."""
    agents = _script("agents")
    res = json.loads((REPO / "results" / "agents-v3" / "results.json").read_text())
    args = agents.parser().parse_args([])
    assert Path(args.out) == REPO / "results" / "agents-v3"
    ours = json.loads(json.dumps({n: agents.asdict(c)
                                  for n, c in agents.configs_from_args(args, res["eval_seeds"]).items()}))
    names = args.methods.split(",")
    assert {"hybrid-fno", "hybrid-mlp", "td3", "cql", "cql-td3"} <= set(res["configs"]) <= set(names)
    for n in res["configs"]:
        assert agents._rootless(ours[n]) == agents._rootless(res["configs"][n]), n
    default_seeds = [int(s) for s in args.seeds.split(",")]
    text = (REPO / "results" / "agents-v3" / "README.md").read_text()
    for n, seeds in res["seeds"].items():
        assert seeds == default_seeds or f"{n}={','.join(map(str, seeds))}" in text, n
    # the offline stage's flags reach cql, cql-td3 and combo (and only them)
    args = agents.parser().parse_args(["--target-gap", "0", "--drop-clipped"])
    moved = agents.configs_from_args(args, res["eval_seeds"])
    assert moved["combo"].cql.target_gap == 0.0 and moved["combo"].cql.drop_clipped
    for n in ("cql", "cql-td3"):
        assert moved[n].cql.target_gap == 0.0 and moved[n].cql.drop_clipped, n
        assert agents.asdict(moved[n].td3) == ours[n]["td3"] and moved[n].cql.alpha == ours[n]["cql"]["alpha"]
    assert all(json.loads(json.dumps(agents.asdict(moved[n]))) == ours[n] for n in ours
               if n not in ("cql", "cql-td3", "combo"))


def test_an_earlier_comparisons_methods_are_reused_only_as_this_one_would_make_them(tmp_path):
    """``--reuse``: a method comes from an earlier results.json only with the same config (its dataset root
    aside), training seeds, held-out seeds and reference rows, and never a targeted one; analyse takes its
    per-method analysis as it stands and pairs hybrid-fno against it."""
    agents = _script("agents")
    cfg = agents.method_configs(2, 2, 0.25, (101, 102, 103), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim",
                                "/here")
    ours = json.loads(json.dumps({n: agents.asdict(c) for n, c in cfg.items()}))
    refs = {"eval": {"recipe": {"summary": {"yield_kg": {"mean": 3500.0}}}}, "train_seeds": [1, 2]}
    seeds = {n: [0, 1, 2] for n in ours}
    elsewhere = {n: {**c, "cql": c["cql"] and {**c["cql"], "root": "/there"}} for n, c in ours.items()}
    prev = {"eval_seeds": [101, 102, 103], "references": refs, "configs": elsewhere, "seeds": seeds,
            "analysis": {"methods": {n: {"final_yield_per_seed": [3600.0, 3610.0, 3620.0]} for n in ours}},
            "runs": {n: [{}] * 3 for n in ours}}
    got = agents.reusable(prev, ours, seeds, [101, 102, 103], refs)
    assert "cql" in got and "td3" in got and "hybrid-fno" not in got       # targeted: never reused
    assert agents.reusable(prev, ours, seeds, [101, 102], refs) == []
    assert agents.reusable(prev, ours, seeds, [101, 102, 103], {**refs, "train_seeds": [1, 3]}) == []
    assert "td3" not in agents.reusable(prev, ours, {**seeds, "td3": [0, 1]}, [101, 102, 103], refs)
    changed = {**ours, "cql": {**ours["cql"], "cql": {**ours["cql"]["cql"], "updates": 1}}}
    assert "cql" not in agents.reusable(prev, changed, seeds, [101, 102, 103], refs)
    # a config recorded before a field existed is that field at its default: reused; the field set, not
    older = {**elsewhere, "cql": {**elsewhere["cql"], "cql": {k: v for k, v in elsewhere["cql"]["cql"].items()
                                                             if k != "drop_clipped"}}}
    assert "cql" in agents.reusable({**prev, "configs": older}, ours, seeds, [101, 102, 103], refs)
    dropping = {**ours, "cql": {**ours["cql"], "cql": {**ours["cql"]["cql"], "drop_clipped": True}}}
    assert "cql" not in agents.reusable({**prev, "configs": older}, dropping, seeds, [101, 102, 103], refs)
    with pytest.raises(ValueError, match="hybrid-fno"):
        agents.analyse({"hybrid-fno": []}, {"train": {"recipe": [], "mpc": []}}, 2,
                       {"hybrid-fno": prev["analysis"]["methods"]["td3"]})
    bad = tmp_path / "results.json"
    bad.write_text("{not json")
    for f in (bad, tmp_path / "missing.json"):
        r = run_main(str(REPO / "scripts" / "agents.py"), "--reuse", str(f), "--work", str(tmp_path / "work"))
        assert r.returncode == 2 and "--reuse" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "work").exists()


def test_a_hybrids_variants_are_planned_and_the_development_seeds_choose_between_them(tmp_path):
    """``--methods hybrid-fno:penalty=0.25`` is hybrid-fno with that HybridConfig field changed (and nothing
    else); a bad variant or development seeds among the held-out ones is a one-line error. On the development
    seeds the gain under each training seed is the policy's mean there minus the recipe's, hybrid-fno is paired
    against each method, and the best of hybrid-fno and the methods that differ from it only in hybrid
    settings (not the world model, not the algorithm) is named."""
    agents = _script("agents")
    cfgs = agents.method_configs(2, 2, 0.25, (101, 102, 103), "fno-pensim-v1", "mlp-pensim-v1", "pensim/indpensim",
                                 None)
    v = agents.variant(cfgs, "hybrid-fno:penalty=1.0:cut=0.5")
    base = cfgs["hybrid-fno"]
    assert (v.hybrid.penalty, v.hybrid.cut) == (1.0, 0.5) and (base.hybrid.penalty, base.hybrid.cut) == (0.25, 0.25)
    assert replace(v, hybrid=replace(v.hybrid, penalty=0.25, cut=0.25)) == base
    assert agents.variant(cfgs, "td3") is cfgs["td3"]
    online = agents.variant(cfgs, "hybrid-fno:lam_online=1")     # an optional number (None: lam throughout)
    assert online.hybrid.lam_online == 1.0 and replace(online, hybrid=replace(online.hybrid, lam_online=None)) == base
    assert agents._key(online) != agents._key(base)
    assert agents._key(replace(base, hybrid=replace(base.hybrid, judges="mlp-pensim-v5"))) != agents._key(base)
    d = agents.asdict(base)
    del d["hybrid"]["lam_online"]                # added after runs were cached: unset, the key is the one before
    del d["hybrid"]["judges"]                    # so too
    del d["moves"]                               # so too (all six moved)
    assert agents._key(base) == agents.hashlib.sha256(json.dumps(
        {**d, "imagination": agents.PAA_FEED_VERSION}, sort_keys=True).encode()).hexdigest()[:12]
    combo = agents.variant(cfgs, "combo:alpha=2.0")             # a CQL method's settings: CQLConfig's fields
    assert combo.cql.alpha == 2.0 and combo.cql.model == "fno-pensim-v1" and combo.obs == "estimated"
    assert replace(combo, cql=replace(combo.cql, alpha=cfgs["combo"].cql.alpha)) == cfgs["combo"]
    fs = agents.variant(cfgs, "cql:moves=Fs+Foil")             # any method's moves: AgentConfig's field
    assert fs.moves == "Fs,Foil" and replace(fs, moves="") == cfgs["cql"] and agents._key(fs) != agents._key(cfgs["cql"])
    assert agents.variant(cfgs, "td3:moves=Fs").moves == "Fs"
    slow = agents.variant(cfgs, "cql:moves=Fs:alpha=0.1:td3.gamma=0.999")    # any method's TD3Config: td3.FIELD
    assert (slow.td3.gamma, slow.cql.alpha, slow.moves) == (0.999, 0.1, "Fs")
    assert replace(slow, td3=cfgs["cql"].td3, cql=cfgs["cql"].cql, moves="") == cfgs["cql"]
    assert agents.variant(cfgs, "combo:moves=Fs:alpha=2.0") == replace(combo, moves="Fs")
    d = agents.asdict(cfgs["cql"])
    del d["moves"]
    assert agents._key(cfgs["cql"]) == agents.hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]
    for bad, msg in (("hybrid-fno:penalty=x", "penalty takes a number"), ("td3:lam=0.5", "only a hybrid"),
                     ("cql:moves=Fs+Fq", "moves must be distinct inputs"), ("cql:moves=", "names the inputs moved once"),
                     ("cql:moves=Fs:moves=Foil", "names the inputs moved once"), ("td3:td3.lam=1", "numeric TD3Config"),
                     ("cql:td3.gamma=1.5", "gamma must be in"),
                     ("cql:lam=0.5", "numeric CQLConfig field"),
                     ("hybrid-fno:model=1", "not FIELD=NUMBER"), ("hybrid-fno:penalty=-1", "penalty must be"),
                     ("hybrid-fno:horizon=2.5", "horizon takes an integer"), ("hybrid-fnoo", "unknown hybrid-fnoo")):
        with pytest.raises(ValueError, match=msg):
            agents.variant(cfgs, bad)
    folder = agents.run_folder(tmp_path, "hybrid-fno:penalty=1.0:cut=0.5", replace(v, seed=1))
    assert ":" not in folder.name and "=" not in folder.name and folder.name.startswith("hybrid-fno_penalty_1.0_cut_0.5-s1-")
    assert agents._beside(folder, "eval").name == folder.name + ".eval.json"
    assert agents.run_folder(tmp_path, "hybrid-fno", base).name == f"hybrid-fno-s0-{agents._key(base)}"
    script = str(REPO / "scripts" / "agents.py")
    for args, msg in ((["--methods", "hybrid-fno:penalty=x"], "--methods: hybrid-fno:penalty=x: penalty takes"),
                      (["--dev-seeds", "115-125"], "must not be held-out seeds"),
                      (["--dev-seeds", "2x"], "--dev-seeds:")):
        r = run_main(script, *args, "--work", str(tmp_path / "w"), "--out", str(tmp_path / "out"))
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()

    names = ["hybrid-fno", "hybrid-fno:penalty=0.25", "hybrid-fno-no-warmup", "hybrid-mlp", "td3"]
    configs = json.loads(json.dumps({n: agents.asdict(agents.variant(cfgs, n)) for n in names}))

    def record(ys):
        return {"dev": {"per_batch": [{"yield_kg": y} for y in ys]}}

    recipe = {"seeds": [201, 202], "yield_kg": [3400.0, 3600.0]}           # mean 3500
    shift = {"hybrid-fno": 100.0, "hybrid-fno:penalty=0.25": 120.0, "hybrid-fno-no-warmup": 50.0,
             "hybrid-mlp": 300.0, "td3": 400.0}
    methods = {n: [record([3400.0 + s + d, 3600.0 + s + d]) for d in (0.0, 10.0, -10.0)] for n, s in shift.items()}
    methods["cql"] = []                                                      # reused: no runs, no development row
    seeds = {n: [0, 1, 2] for n in methods}
    dev = agents.development(methods, recipe, seeds, configs)
    assert dev["recipe_kg"] == 3500.0 and set(dev["methods"]) == set(shift)
    assert np.allclose(dev["methods"]["hybrid-fno"]["gain_kg"], [100.0, 110.0, 90.0])
    p = dev["paired_vs_hybrid_fno"]["hybrid-fno:penalty=0.25"]
    assert abs(p["mean_kg"] + 20.0) < 1e-9 and np.allclose(p["per_training_seed_kg"], [-20.0] * 3) and p["matched"]
    assert dev["candidates"] == ["hybrid-fno", "hybrid-fno:penalty=0.25", "hybrid-fno-no-warmup"]
    assert dev["best"] == "hybrid-fno:penalty=0.25"
    # the README's development table and choice
    import types

    full = {"yield_kg": 3500.0, "final_P_g_L": 27.0, "X_MAE": 6.0, "P_MAE": 15.0, "P_ITAE": 1000.0,
            "constraint_violations": 0.0}
    res = {"analysis": {"methods": {}, "paired_vs_hybrid_fno": {}, "mpc_gain_on_train_seeds_kg": 0.0},
           "references": {"eval": {"recipe": {"summary": {k: {"mean": x} for k, x in full.items()}}}},
           "configs": {}, "runs": {}, "development": dev}
    args = types.SimpleNamespace(online_batches=2, envs=2, argv=[])
    agents.write_readme(tmp_path / "README.md", res, args, {}, [101, 102, 103], {})
    text = (tmp_path / "README.md").read_text()
    assert "## Development seeds 201–202 (where settings are chosen)" in text and "gives 3500.0 kg there" in text
    assert ("| hybrid-fno:penalty=0.25 | +120.0 ± +10.0 | +120.0 / +130.0 / +110.0 | -20.0 | [-20.0, -20.0] | "
            "-20.0 / -20.0 / -20.0 |") in text
    assert "| hybrid-fno | +100.0 ± +10.0 | +100.0 / +110.0 / +90.0 | – | – | – |" in text
    assert "the highest mean gain on the development seeds: **hybrid-fno:penalty=0.25** (+120.0 kg)" in text
