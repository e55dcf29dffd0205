"""pendata.parallel: independent jobs here or as Ray tasks, with the same results; the scripts' jobs through it.

Ray is in the test extra, so these run on every fresh install and in CI (not skipped)."""
import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import pytest
import ray

from pendata.parallel import BackendError, check_backend, ray_map, run_jobs

from .inprocess import run_main

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module (run_jobs and ray_map join a running one)."""
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    yield
    ray.shutdown()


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


@pytest.mark.parametrize("script", ["agents", "compare_families"])
def test_the_scripts_refuse_a_bad_backend_in_one_line(script):
    for args, msg in ((["--backend", "dask"], "invalid choice: 'dask'"),
                      (["--address", "127.0.0.1:6379"], "needs --backend ray")):
        r = run_main(str(REPO / "scripts" / f"{script}.py"), *args)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr

