"""Integrity end to end (issue 19): what `load` returns is what `verify` checked, workers die with their
parent, bounded memory, clean failures on a full disk, checked checkpoints, a strict env, atomic outputs.

One test (or a few) per numbered case of the issue; each failed on the code before the fix.
"""
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import weakref
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pendata
from pendata import store
from pendata.generate import GenerateConfig, generate

from .inprocess import run_main


def run(*args, env=None, module="pendata.cli", timeout=600):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=timeout)


def run_script(code: str, *args):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 4-batch dataset (3 train, 1 test), built once; tests work on copies."""
    root = tmp_path_factory.mktemp("tiny")
    return generate(GenerateConfig(batches=4, split=(0.75, 0, 0.25)), root).path


def _copy(tiny, tmp_path) -> tuple[Path, Path]:
    root = tmp_path / "root"
    root.mkdir()
    shutil.copytree(tiny, root / tiny.name)
    return root, root / tiny.name


def _bump_value(path: Path, column: str = "X", row: int = 5) -> float:
    """Change one value of a Parquet file in place (the file stays valid Parquet); the new value."""
    t = pq.read_table(path)
    x = t.column(column).to_numpy().copy()
    x[row] += 1.0
    t = t.set_column(t.column_names.index(column), column, pa.array(x))
    pq.write_table(t, path, row_group_size=t.num_rows // len(set(t.column("batch").to_pylist())),
                   compression="zstd")
    return float(x[row])


def _reseal(folder: Path, rel: str) -> None:
    """Write a changed file's sha256 into the manifest and recompute the manifest's self-hash."""
    m = store.read_manifest(folder)
    m["files"][rel] = store.sha256_file(folder / rel)
    store.write_manifest(folder, m)


# ---------------------------------------------------------------- 1. load and arrays read the same bytes
def test_1_load_and_arrays_agree_after_a_value_changes_in_place(tiny, tmp_path):
    root, folder = _copy(tiny, tmp_path)
    rel = "data/steps-train.parquet"
    before = pendata.load("pensim/indpensim-v1", split="train", root=root)[5]["X"]   # fills the datasets cache
    new = _bump_value(folder / rel)
    # a file that no longer matches its manifest is refused by both loaders, naming it
    for loader in (pendata.load, pendata.arrays):
        with pytest.raises(store.StoreError, match="steps-train.parquet.*does not match the manifest"):
            loader("pensim/indpensim-v1", split="train", root=root)
    # with the manifest re-sealed, both read the new bytes (not the cache's copy of the old ones)
    _reseal(folder, rel)
    loaded = pendata.load("pensim/indpensim-v1", split="train", root=root)[5]["X"]
    arr = pendata.arrays("pensim/indpensim-v1", split="train", channels=["X"], dtype=np.float64, root=root)
    assert loaded == pytest.approx(new) and arr.values[0, 5, 0] == pytest.approx(new)
    assert loaded != pytest.approx(before)


# ---------------------------------------------------------------- 2. the fingerprint is re-checked
def test_2_verify_recomputes_the_fingerprint_and_a_variant_refuses_a_tampered_parent(tiny, tmp_path):
    root, folder = _copy(tiny, tmp_path)
    assert store.verify(folder)["fingerprint"] == store.content_fingerprint(folder)
    rel = "data/steps-train.parquet"
    _bump_value(folder / rel)
    _reseal(folder, rel)                         # every sha256 matches; only the content fingerprint does not
    with pytest.raises(store.StoreError, match="fingerprint"):
        store.verify(folder)
    r = run_main("pendata.cli", "verify", str(folder))
    assert r.returncode == 1 and "fingerprint" in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
    r = run_main("pendata.cli", "variant", str(folder), "--resample", "24min", "--out", str(root), "--quiet")
    assert r.returncode == 2 and "fingerprint" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in root.iterdir() if not p.name.endswith(".lock")) == ["indpensim-v1"]


# ---------------------------------------------------------------- 3. workers die with their parent
def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_3_pool_workers_die_when_the_parent_is_killed(tmp_path):
    root = tmp_path / "root"
    proc = subprocess.Popen([sys.executable, "-m", "pendata.cli", "generate", "--batches", "100", "--strategy",
                             "recipe", "--workers", "2", "--out", str(root), "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
            if len(workers) == 2:
                break
            time.sleep(0.05)
        assert len(workers) == 2, "the pool never started two workers"
        time.sleep(1.0)                                      # let them import and start on their units
        helpers = _children(proc.pid)                        # the workers and multiprocessing's resource tracker
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        time.sleep(5.0)
        survivors = [p for p in helpers if _alive(p)]
        assert not survivors, f"still running 5 s after the parent was killed: {survivors}"
    finally:
        for p in workers + _children(proc.pid):
            if _alive(p):
                os.kill(p, signal.SIGKILL)


# ---------------------------------------------------------------- 4. bounded memory
def test_4_simulate_streams_chunks_and_holds_one_at_a_time(tmp_path, monkeypatch):
    import pendata.sim as sim
    from pendata import cli

    real = sim.simulate
    live: list = []
    calls: list[int] = []

    def spy(seeds, **kw):
        res = real(seeds, **kw)
        calls.append(len(seeds))
        live.append(weakref.ref(res.table))
        assert sum(r() is not None for r in live) <= 2, "earlier chunks are still held in memory"
        return res

    monkeypatch.setattr(sim, "simulate", spy)
    monkeypatch.setattr(cli, "SIM_CHUNK", 2, raising=False)
    out = tmp_path / "runs.parquet"
    assert cli.main(["simulate", "--seeds", "1-5", "--out", str(out), "--quiet"]) == 0
    assert calls == [2, 2, 1]
    pf = pq.ParquetFile(out)
    assert pf.metadata.num_row_groups == 5                            # one row group per batch, as before
    got, whole = pf.read(), real([1, 2, 3, 4, 5]).table                # the very rows of one whole run
    assert got.schema.equals(whole.schema)
    for name in whole.column_names:
        assert np.array_equal(got.column(name).to_numpy(), whole.column(name).to_numpy(), equal_nan=True), name
    csv = tmp_path / "runs.csv"
    assert cli.main(["simulate", "--seeds", "1-3", "--out", str(csv), "--quiet"]) == 0
    import pyarrow.csv as pacsv
    assert pacsv.read_csv(csv).num_rows == 3 * 1151                  # one header, then every chunk's rows


def test_4_a_parquet_output_beyond_its_bound_is_refused_up_front(tmp_path):
    r = run("simulate", "--seeds", "1-100000", "--out", str(tmp_path / "x.parquet"), timeout=60)   # not run
    assert r.returncode == 2 and "at most 10000" in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------- 5. disk full
_DISK_FULL = """
    import errno, sys
    import pyarrow.parquet as pq

    class Full:
        '''A file on a disk that fills up after a few kB (and stays full, so closing fails too).'''
        def __init__(self, path):
            self.fh, self.n, self.closed = open(path, "wb"), 0, False
        def write(self, b):
            self.n += len(b)
            if self.n > 4000:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.fh.write(b)
        def flush(self):
            pass
        def tell(self):
            return self.n
        def close(self):
            self.fh.close()
            self.closed = True
        def writable(self):
            return True
        def seekable(self):
            return False

    init = pq.ParquetWriter.__init__
    def full_init(self, where, *a, **k):
        init(self, Full(str(where)) if "/build/data/" in str(where) else where, *a, **k)
    pq.ParquetWriter.__init__ = full_init
    from pendata.cli import main
    sys.exit(main(sys.argv[1:]))
"""


def test_5_a_full_disk_is_one_line_naming_it_and_resume_finishes(tmp_path):
    root = tmp_path / "root"
    args = ["generate", "--batches", "4", "--split", "0.75,0,0.25", "--out", str(root), "--quiet", "--workers", "1"]
    r = run_script(_DISK_FULL, *args)
    assert r.returncode == 1, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr          # no "Exception ignored ... __del__"
    msg = r.stderr.lower()
    assert "no space left on device" in msg and "--resume" in msg and "damaged" not in msg, r.stderr
    partial = root / ".indpensim-v1.partial"
    assert partial.is_dir() and not (partial / "build").exists()      # the half-assembled copy is freed
    assert not (root / "indpensim-v1").exists()
    r = run(*args, "--resume")
    assert r.returncode == 0, r.stderr
    clean = generate(GenerateConfig(batches=4, split=(0.75, 0, 0.25)), tmp_path / "clean")
    assert store.verify(root / "indpensim-v1")["fingerprint"] == clean.manifest["fingerprint"]


# ---------------------------------------------------------------- 6. checkpoints
def _world_model(tmp_path):
    from operators.base import ModelConfig
    from operators.registry import FAMILIES

    model = FAMILIES["mlp"](ModelConfig("mlp", {"hidden": 8, "layers": 1}))
    folder = tmp_path / "wm"
    model.save(folder)
    return model, folder


def _edit_config(folder: Path, **changes) -> None:
    cfg = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**cfg, **changes}))


def _poison_weights(folder: Path, name: str | None = None, reseal: bool = True) -> None:
    """Replace one tensor by NaN (a valid safetensors file); reseal the hash so only the NaN check can see it."""
    from safetensors.torch import load_file, save_file

    t = load_file(str(folder / "model.safetensors"))
    name = name or next(k for k, v in t.items() if v.is_floating_point())
    t[name] = t[name].clone().fill_(float("nan"))
    save_file(t, str(folder / "model.safetensors"))
    if reseal:
        _edit_config(folder, weights_sha256=store.sha256_file(folder / "model.safetensors"))


def test_6_world_model_weights_are_hashed_and_checked(tmp_path):
    from operators.base import ModelError, load

    model, folder = _world_model(tmp_path)
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["weights_sha256"] == store.sha256_file(folder / "model.safetensors")
    assert load(folder).config == model.config
    blob = bytearray((folder / "model.safetensors").read_bytes())
    blob[-3] ^= 0x01                                          # a weight changed, the file still parses
    (folder / "model.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ModelError, match="sha256"):
        load(folder)
    _poison_weights(folder)
    with pytest.raises(ModelError, match="not finite"):
        load(folder)


@pytest.mark.parametrize("key,value,msg", [
    ("stats", "x", "stats must be"), ("stats", {"state_mean": "abc"}, "state_mean"),
    ("stats", {"state_std": [float("nan")] * 14}, "state_std"), ("stats", {"rate_std": [1.0] * 3}, "rate_std"),
    ("stats", {"state_std": [0.0] * 14}, "state_std"), ("stats", {"bogus": [1.0]}, "bogus"),
    ("family", 3, "family"), ("states", "X", "states"), ("actions", [1, 2], "actions"),
    ("states", [], "states"), ("dataset", [], "dataset"), ("training", 5, "training"),
    ("schema_version", "1", "schema_version"), ("train_dt_h", float("nan"), "train_dt_h"),
    ("hyper", {"hidden": [8]}, "hyper"), ("weights_sha256", 12, "weights_sha256")])
def test_6_every_world_model_config_field_is_type_checked(tmp_path, key, value, msg):
    from operators.base import ModelError, load

    _, folder = _world_model(tmp_path)
    _edit_config(folder, **{key: value})
    with pytest.raises(ModelError, match=msg) as info:
        load(folder)
    assert "\n" not in str(info.value)


def test_6_a_checkpoint_without_the_hash_or_with_nan_is_refused_by_the_cli(tiny, tmp_path):
    _, folder = _world_model(tmp_path)
    _edit_config(folder, stats="x")
    r = run_main("operators.cli", "benchmark", "--dataset", str(tiny), "--models", str(folder))
    assert r.returncode == 2 and "stats" in r.stderr and "Traceback" not in r.stderr, r.stderr
    _, folder = _world_model(tmp_path / "b")
    _poison_weights(folder)
    r = run_main("operators.cli", "benchmark", "--dataset", str(tiny), "--models", str(folder))
    assert r.returncode == 2 and "not finite" in r.stderr and "Traceback" not in r.stderr, r.stderr
    cfg = json.loads((folder / "config.json").read_text())
    del cfg["weights_sha256"]
    (folder / "config.json").write_text(json.dumps(cfg))
    r = run_main("operators.cli", "benchmark", "--dataset", str(tiny), "--models", str(folder))
    assert r.returncode == 2 and "weights_sha256" in r.stderr and "Traceback" not in r.stderr, r.stderr


def _policy(tmp_path):
    import torch

    from pendata.env import ENV_ACTIONS, OBS_SETS
    from policies.networks import Actor, PolicyConfig, save_policy

    names = OBS_SETS["online"]
    cfg = PolicyConfig(algo="td3", obs="online", obs_names=names, n_act=len(ENV_ACTIONS), hidden=8,
                       obs_mean=(0.0,) * len(names), obs_std=(1.0,) * len(names))
    torch.manual_seed(0)
    folder = save_policy(tmp_path / "agent", cfg, {"actor": Actor(len(names), len(ENV_ACTIONS), 8)}, "card\n")
    return cfg, folder


@pytest.mark.parametrize("key,value,msg", [
    ("obs_std", "abc", "obs_std"), ("obs_mean", [float("nan")] * 21, "obs_mean"), ("obs_std", [0.0] * 21, "obs_std"),
    ("n_act", "6", "n_act"), ("hidden", 0, "hidden"), ("algo", 1, "algo"), ("obs_names", "t_h", "obs_names"),
    ("training", [], "training"), ("schema_version", 1.5, "schema_version"), ("obs_mean", [0.0] * 3, "obs_mean")])
def test_6_every_policy_config_field_is_type_checked(tmp_path, key, value, msg):
    from policies.networks import PolicyError, load_policy

    _, folder = _policy(tmp_path)
    _edit_config(folder, **{key: value})
    with pytest.raises(PolicyError, match=msg) as info:
        load_policy(folder)
    assert "\n" not in str(info.value)


def test_6_policy_weights_are_hashed_and_checked(tmp_path):
    from policies.networks import PolicyError, load_policy

    cfg, folder = _policy(tmp_path)
    assert json.loads((folder / "config.json").read_text())["weights_sha256"] == \
        store.sha256_file(folder / "model.safetensors")
    assert load_policy(folder).config == cfg
    _poison_weights(folder, reseal=False)
    with pytest.raises(PolicyError, match="sha256"):
        load_policy(folder)
    _edit_config(folder, weights_sha256=store.sha256_file(folder / "model.safetensors"))
    with pytest.raises(PolicyError, match="not finite"):
        load_policy(folder)


def test_6_published_checkpoints_carry_the_hash_of_their_unchanged_weights():
    from operators import load_pretrained
    from operators.zoo import published, zoo_root

    names = published()
    assert {"fno-pensim-v1", "mlp-pensim-v1", "lstm-pensim-v1"} <= set(names)
    repo = Path(__file__).resolve().parent.parent
    for folder in [zoo_root() / n for n in names] + [repo / "results" / "control-v1" / "td3-agent"]:
        cfg = json.loads((folder / "config.json").read_text())
        assert cfg["weights_sha256"] == store.sha256_file(folder / "model.safetensors"), folder
    load_pretrained("fno-pensim-v1")


# ---------------------------------------------------------------- 7. the env
def test_7_a_step_after_the_end_or_before_reset_asks_for_reset():
    import gymnasium as gym

    from pendata.env import PenSimEnv

    env = PenSimEnv(dt_minutes=600)                 # 23 steps a batch
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.step(np.zeros(6))
    env.reset(seed=1)
    for _ in range(23):
        *_, term, _, _ = env.step(np.zeros(6))
    assert term
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.step(np.zeros(6))
    env.reset(seed=1)
    env.step(np.zeros(6))


@pytest.mark.parametrize("action", [None, "abc", np.zeros(5), np.zeros((2, 6)), [[1, 2]], {"a": 1},
                                    np.array(["1"] * 6), [1, 2, 3, 4, 5, "x"]])
def test_7_a_malformed_action_is_one_clear_value_error(action):
    from pendata.env import PenSimEnv, PenSimVectorEnv

    env = PenSimEnv(dt_minutes=600)
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action") as info:
        env.step(action)
    assert "\n" not in str(info.value) and "reshape" not in str(info.value)
    vec = PenSimVectorEnv(2, dt_minutes=600)
    vec.reset(seed=1)
    with pytest.raises(ValueError, match="action"):
        vec.step(action if action is not None and np.ndim(action) != 2 else np.zeros((3, 6)))


def test_7_infinite_actions_clip_like_huge_ones():
    from pendata.env import PenSimEnv

    def first_step(a):
        env = PenSimEnv(dt_minutes=600)
        env.reset(seed=3)
        obs, r, *_, info = env.step(np.array(a, dtype=np.float64))
        return obs, r, info["constraint_violations"]

    for sign in (1.0, -1.0):
        inf = first_step([sign * np.inf, 0, 0, 0, 0, 0])
        huge = first_step([sign * 1e30, 0, 0, 0, 0, 0])
        assert np.array_equal(inf[0], huge[0]) and inf[1] == huge[1] and inf[2] == huge[2] == 1
        assert not np.array_equal(inf[0], first_step([0, 0, 0, 0, 0, 0])[0])


@pytest.mark.parametrize("seed", [2**63, -1, 2**32, True, 1.5])
def test_7_seeds_out_of_range_are_a_clear_error(seed):
    from pendata.env import PenSimEnv, PenSimVectorEnv

    with pytest.raises(ValueError, match="seed.*0 .. 4294967231"):
        PenSimEnv(dt_minutes=600).reset(seed=seed)
    with pytest.raises(ValueError, match="seed.*0 .. 4294967231"):
        PenSimVectorEnv(2, dt_minutes=600).reset(seed=[1, seed])
    PenSimEnv(dt_minutes=600).reset(seed=4294967231)


def test_7_valid_actions_give_bit_identical_observations_and_rewards():
    """The action checks leave valid actions untouched: beyond +-1 is the bound, NaN the recipe (0).

    An env given raw actions (out of range, one NaN) and an env given the same actions already
    sanitised by hand produce bit-identical observations and rewards. (A recorded hash of the
    trajectory was machine-dependent: the compiled kernel's floating point differs between CPUs.)
    """
    from pendata.env import PenSimEnv, PenSimVectorEnv

    raw_env, ref_env = PenSimEnv(obs="estimated", dt_minutes=600), PenSimEnv(obs="estimated", dt_minutes=600)
    o1, _ = raw_env.reset(seed=7)
    o2, _ = ref_env.reset(seed=7)
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for k in range(23):
        a = rng.uniform(-1.2, 1.2, 6).astype(np.float32)
        if k == 3:
            a[2] = np.nan
        clean = np.clip(np.where(np.isnan(a), 0.0, a), -1.0, 1.0).astype(np.float32)
        o1, r1, t1, _, info = raw_env.step(a)
        o2, r2, t2, _, _ = ref_env.step(clean)
        assert np.array_equal(o1, o2) and r1 == r2 and t1 == t2, k
    assert info["constraint_violations"] > 0
    raw_vec, ref_vec = PenSimVectorEnv(3, obs="oracle", dt_minutes=600), PenSimVectorEnv(3, obs="oracle",
                                                                                        dt_minutes=600)
    assert np.array_equal(raw_vec.reset(seed=11)[0], ref_vec.reset(seed=11)[0])
    for _ in range(23):
        a = rng.uniform(-1.1, 1.1, (3, 6))
        o1, r1, *_ = raw_vec.step(a)
        o2, r2, *_ = ref_vec.step(np.clip(a, -1.0, 1.0))
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2)


# ---------------------------------------------------------------- 8. the smaller items
def test_8_a_partial_with_an_unwritten_config_is_reused_not_stranded(tiny, tmp_path):
    root = tmp_path / "root"
    shell = root / ".indpensim-v1.partial"
    (shell / "parts").mkdir(parents=True)
    (shell / "config.json").write_text("")            # killed while the config was being written
    out = generate(GenerateConfig(batches=4, split=(0.75, 0, 0.25)), root)
    assert out.id == "pensim/indpensim-v1"
    assert sorted(p.name for p in root.iterdir()) == [".indpensim.lock", "indpensim-v1"]


def test_8_a_build_killed_after_its_rename_is_listed_once_and_cleaned(tiny, tmp_path):
    root, folder = _copy(tiny, tmp_path)
    left = root / ".indpensim-v1.partial"             # SIGKILL after the final rename, before the clean-up
    (left / "parts").mkdir(parents=True)
    (left / "config.json").write_text(json.dumps(store.read_manifest(folder)["config"], sort_keys=True))
    r = run("list", "--root", str(root))
    assert r.returncode == 0 and "interrupted" not in r.stdout and r.stdout.count("pensim/indpensim-v1") == 1
    assert [e.complete for e in store.entries(root)] == [True]
    generate(GenerateConfig(batches=4, split=(0.75, 0, 0.25)), root)
    assert not left.exists()


def test_8_roots_may_be_strings(tiny, tmp_path):
    root, _ = _copy(tiny, tmp_path)
    assert len(pendata.load("pensim/indpensim-v1", split="test", root=str(root))) == 1151
    assert pendata.arrays("pensim/indpensim-v1", split="test", root=str(root)).values.shape[0] == 1


def test_8_simulate_writes_rows_and_spectra_together_or_neither(tmp_path, monkeypatch):
    from pendata import cli

    real = os.replace
    calls = []

    def replace(src, dst):
        if Path(dst).parent != tmp_path:          # not ours (e.g. a compiler cache)
            return real(src, dst)
        calls.append(Path(dst).name)
        if len(calls) == 2:
            raise OSError(errno.EIO, "Input/output error")
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "runs.parquet"
    assert cli.main(["simulate", "--seeds", "1", "--dt-minutes", "600", "--raman", "--out", str(out),
                     "--quiet"]) != 0
    assert calls[0] == "runs.parquet"                                 # the rows first, then the spectra
    assert sorted(p.name for p in tmp_path.iterdir()) == []           # nor any temporary file


_SIGINT_IN_CALLBACK = """
    import os, signal, sys, weakref
    import pendata.generate as g

    # as in a terminal: a job started in the background (`cmd &`) inherits SIGINT ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)

    compute = g.GenerateSpec.compute
    def interrupted_compute(self, u):
        class Obj:
            pass
        def callback(ref):            # Ctrl-C arrives while Python runs a weakref callback
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100000):
                pass
        obj = Obj()
        ref = weakref.ref(obj, callback)
        del obj
        return compute(self, u)
    g.GenerateSpec.compute = interrupted_compute
    from pendata.cli import main
    sys.exit(main(sys.argv[1:]))
"""


def test_8_a_sigint_swallowed_by_a_weakref_callback_still_interrupts(tmp_path):
    root = tmp_path / "root"
    r = run_script(_SIGINT_IN_CALLBACK, "generate", "--batches", "2", "--out", str(root), "--quiet")
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert "interrupted" in r.stderr and "--resume" in r.stderr
    assert not (root / "indpensim-v1").exists()


def test_8_the_figure_legend_tells_two_runs_of_one_policy_apart(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from policies.evaluate import figure

    t = np.arange(4) * 0.2
    trace = {c: t.copy() for c in ("t_h", "X", "P", "S", "V", "Fs", "yield_kg")}
    runs = [{"policy": name, "obs": obs, "seeds": [1], "traces": [trace]}
            for name, obs in (("recipe", "online"), ("mpc:fno-pensim-v1", "oracle"), ("mpc:fno-pensim-v1",
                                                                                      "estimated"))]
    figs = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    figure(tmp_path / "eval.png", runs)
    labels = [t.get_text() for t in figs[0].axes[0].get_legend().get_texts()]
    assert len(labels) == 3 and len(set(labels)) == 3, labels
    assert labels[0] == "recipe" and all("mpc:fno-pensim-v1" in x for x in labels[1:])
