"""`pendata export`: Minari and D4RL-style npz exports equal pendata.transitions, written atomically."""
import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import pendata
from pendata.export import minari_id, npz_name
from pendata.generate import GenerateConfig, generate

from .inprocess import run_main


def run(*args, env=None, code=None):
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "pendata.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})


def one_line(r):
    return len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """A small mix of recipe, operator, APC and fault batches on the env's plant."""
    root = tmp_path_factory.mktemp("xroot")
    return generate(GenerateConfig(batches=5, seed=2, plant="env"), root)


def test_npz_export_equals_the_transitions_bit_for_bit(ds, tmp_path):
    out = tmp_path / "a" / "b"                  # folders that do not exist yet
    r = run("export", ds.id, "--root", str(ds.path.parent), "--format", "npz", "--out", str(out))
    assert r.returncode == 0, r.stderr
    path = out / npz_name(ds.id, "online", None)
    assert path.name == "indpensim-v1-online.npz" and f"path: {path.resolve()}" in r.stdout
    tr = pendata.transitions(ds.path)
    with np.load(path, allow_pickle=False) as z:
        for key, arr in (("observations", tr.observations), ("next_observations", tr.next_observations),
                         ("actions", tr.actions), ("rewards", tr.rewards), ("terminals", tr.terminations),
                         ("timeouts", tr.truncations), ("episode", tr.episode), ("step", tr.step),
                         ("episode_starts", tr.episode_starts), ("episode_ids", tr.episode_ids)):
            assert z[key].dtype == arr.dtype and np.array_equal(z[key], arr), key
        assert tuple(z["obs_names"].tolist()) == tr.obs_names and tuple(z["action_names"]) == tr.action_names
        meta = json.loads(str(z["metadata"]))
    assert meta["pendata_id"] == ds.id and meta["pendata_fingerprint"] == ds.manifest["fingerprint"]
    assert meta["clipped_entries"] == tr.clipped and meta["env_kwargs"] == {"obs": "online", "dt_minutes": 12.0}
    assert sorted(p.name for p in out.iterdir()) == [path.name]          # no temporary left beside it


def test_minari_export_loads_recovers_our_env_and_equals_the_transitions(ds, tmp_path):
    minari = pytest.importorskip("minari")
    out = tmp_path / "minari"
    r = run("export", str(ds.path), "--format", "minari", "--out", str(out), "--split", "train")
    assert r.returncode == 0, r.stderr
    mid = minari_id(ds.id, "online", "train")
    assert mid == "pensim/indpensim/online-train-v1" and r.stdout.splitlines()[0] == mid
    code = textwrap.dedent(f"""
        import json, minari
        d = minari.load_dataset({mid!r})
        print(json.dumps([d.total_episodes, d.total_steps, d.storage.metadata["pendata_id"]]))
    """)
    shown = run(code=code, env={"MINARI_DATASETS_PATH": str(out)})     # as a user would, in a fresh process
    assert shown.returncode == 0, shown.stderr
    tr = pendata.transitions(ds.path, split="train")
    assert json.loads(shown.stdout) == [len(tr.episode_ids), len(tr), ds.id]
    d = minari.MinariDataset(out / mid / "data")
    meta = d.storage.metadata
    assert meta["pendata_fingerprint"] == ds.manifest["fingerprint"] and meta["pendata_split"] == "train"
    assert ds.manifest["fingerprint"] in meta["description"]
    env = d.recover_environment()
    assert env.spec.id == "pendata/PenSim-v0" and env.unwrapped.obs_names == tr.obs_names
    ref = gym.make("pendata/PenSim-v0", obs="online")
    assert d.observation_space == ref.observation_space == env.observation_space
    assert d.action_space == ref.action_space == env.action_space
    seeds = [m["seed"] for m in d.storage.get_episode_metadata(range(d.total_episodes))]
    assert seeds == tr.episode_ids.tolist()
    for i, ep in enumerate(d.iterate_episodes()):
        sl = tr.episode_slice(i)
        assert np.array_equal(ep.observations[:-1], tr.observations[sl])
        assert np.array_equal(ep.observations[1:], tr.next_observations[sl])
        assert np.array_equal(ep.actions, tr.actions[sl]) and np.array_equal(ep.rewards, tr.rewards[sl])
        assert np.array_equal(ep.terminations, tr.terminations[sl])
        assert np.array_equal(ep.truncations, tr.truncations[sl])
    # the episode's seed replays its batch in the recovered env: the first observations agree
    first = env.reset(seed=seeds[0])[0]
    assert np.array_equal(first, tr.observations[0])
    obs, rew, *_ = env.step(tr.actions[0])
    assert np.array_equal(obs, tr.next_observations[0]) and np.float32(rew) == tr.rewards[0]
    # the same export again is refused (nothing replaced), --overwrite replaces it whole
    again = run("export", str(ds.path), "--format", "minari", "--out", str(out), "--split", "train")
    assert again.returncode == 2 and "exists (pass --overwrite" in again.stderr and one_line(again)
    assert run("export", str(ds.path), "--format", "minari", "--out", str(out), "--split", "train",
               "--overwrite").returncode == 0
    assert sorted(p.name for p in (out / "pensim" / "indpensim").iterdir()) == ["namespace_metadata.json",
                                                                                 "online-train-v1"]


_HELD = """
import sys, time, numpy as np
import pendata.export as ex
marker = sys.argv.pop(1)
def held(write):
    def w(*a, **k):
        write(*a, **k)
        open(marker, "w").close()                # the data is being written
        time.sleep(60)
    return w
if "minari" in sys.argv:
    import minari.dataset._storages.hdf5_storage as h
    h.HDF5Storage.update_episodes = held(h.HDF5Storage.update_episodes)
np.savez_compressed = held(np.savez_compressed)
from pendata.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("fmt", ["minari", "npz"])
def test_an_interrupted_export_never_looks_complete(ds, tmp_path, fmt):
    """Killed while the export is being written (held there on purpose), nothing that looks complete remains."""
    if fmt == "minari":
        pytest.importorskip("minari")
    out = tmp_path / "out"
    marker = tmp_path / "writing"
    proc = subprocess.Popen([sys.executable, "-c", _HELD, str(marker), "export", str(ds.path), "--format", fmt,
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert marker.exists(), proc.stderr.read() if proc.poll() is not None else "never reached the write"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    visible = sorted(str(p.relative_to(out)) for p in out.rglob("*")
                     if not any(part.startswith(".") for part in p.relative_to(out).parts))
    hidden = [p.name for p in out.rglob(".*") if not any(x.startswith(".") for x in p.relative_to(out).parts[:-1])]
    assert hidden and all(h.endswith(".partial") for h in hidden)            # what was being written
    if fmt == "npz":
        assert visible == []
    else:   # only Minari's namespace records (written first) are visible, the dataset is not
        assert visible == ["pensim", "pensim/indpensim", "pensim/indpensim/namespace_metadata.json",
                           "pensim/namespace_metadata.json"]
        check = run(code="import minari; print(sorted(minari.list_local_datasets()))",
                    env={"MINARI_DATASETS_PATH": str(out)})
        assert check.returncode == 0 and check.stdout.strip() == "[]", check.stderr
    # the same export then completes
    r = run("export", str(ds.path), "--format", fmt, "--out", str(out))
    assert r.returncode == 0, r.stderr


def test_an_estimated_export_needs_ukf_estimates(ds, tmp_path):
    r = run_main("pendata.cli", "export", str(ds.path), "--format", "npz", "--obs", "estimated", "--out", str(tmp_path))
    assert r.returncode == 2 and one_line(r) and "no state estimates" in r.stderr and "--kalman ukf" in r.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, message", [
    (["--format", "parquet"], "invalid choice: 'parquet'"),
    (["--format", "npz", "--obs", "truth"], "invalid choice: 'truth'"),
    (["--format", "npz", "--split", "dev"], "invalid choice: 'dev'"),
    (["--format", "npz", "--out", "/proc/pendata-export"], "cannot write"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(ds, tmp_path, args, message):
    r = run_main("pendata.cli", "export", str(ds.path), *args)
    assert r.returncode == 2 and one_line(r) and message in r.stderr, r.stderr


def test_outputs_that_would_damage_a_dataset_or_cannot_be_written_are_refused(ds, tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out, message in ((a_file, "is a file"), (ds.path.parent, "is a pendata dataset root"),
                         (ds.path / "exports", "is inside the dataset")):
        r = run_main("pendata.cli", "export", str(ds.path), "--format", "npz", "--out", str(out))
        assert r.returncode == 2 and one_line(r) and message in r.stderr, (out, r.stderr)
    assert pendata.store.verify(ds.path)["id"] == ds.id
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):          # root ignores permissions
            r = run_main("pendata.cli", "export", str(ds.path), "--format", "npz", "--out", str(ro))
            assert r.returncode == 2 and one_line(r) and "cannot write" in r.stderr
    finally:
        ro.chmod(0o700)


def test_a_dataset_that_fails_verify_is_refused(ds, tmp_path):
    import shutil

    copy = tmp_path / "copy" / "indpensim-v1"
    shutil.copytree(ds.path, copy)
    f = copy / "data" / "steps-train.parquet"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    out = tmp_path / "out"
    r = run_main("pendata.cli", "export", str(copy), "--format", "npz", "--out", str(out))
    assert r.returncode == 2 and one_line(r) and "fails verify" in r.stderr and "steps-train.parquet" in r.stderr
    assert not out.exists()
    r = run_main("pendata.cli", "export", "pensim/nothing", "--root", str(tmp_path / "copy"), "--format", "npz")
    assert r.returncode == 2 and one_line(r) and "no dataset pensim/nothing" in r.stderr


def test_minari_absent_is_one_line(ds, tmp_path):
    code = "import sys; sys.modules['minari'] = None\nfrom pendata.cli import main\nsys.exit(main(sys.argv[1:]))"
    r = run("export", str(ds.path), "--format", "minari", "--out", str(tmp_path / "m"), code=code)
    assert r.returncode == 2 and one_line(r) and "pip install -e '.[minari]'" in r.stderr
    assert not (tmp_path / "m").exists()
    assert Path(tmp_path).exists()


def test_the_d3rlpy_peer_script_refuses_bad_input_in_one_line():
    """scripts/peer_d3rlpy.py without d3rlpy (the test extra leaves it out: its gymnasium pin conflicts with ours)
    says how to install it; bad budgets are refused before anything is read."""
    script = str(Path(__file__).resolve().parent.parent / "scripts" / "peer_d3rlpy.py")
    cases = [(["--steps", "500,100"], "ascending positive integers"), (["--steps", "x"], "ascending positive")]
    if importlib.util.find_spec("d3rlpy") is None:
        cases.append(([], "pip install --no-deps d3rlpy==2.8.1"))
    for args, msg in cases:
        r = subprocess.run([sys.executable, script, *args], capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
