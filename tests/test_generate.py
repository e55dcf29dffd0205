"""`pendata generate`, the dataset layout, versions, fingerprints, verify, crash safety."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import pendata
from pendata import store
from pendata.generate import ConfigError, GenerateConfig, GenerateSpec, generate

from .inprocess import run_main


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "pendata.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("root")
    r = run("generate", "--batches", "12", "--out", str(root), "--quiet")
    assert r.returncode == 0, r.stderr
    return root, r.stdout


def test_generate_prints_id_path_and_yields_by_strategy(small):
    root, out = small
    lines = out.splitlines()
    assert lines[0] == "pensim/indpensim-v1"
    assert lines[1] == f"path: {(root / 'indpensim-v1').resolve()}"
    for strat in ("recipe", "operator", "apc", "fault"):
        assert any(ln.strip().startswith(strat) and "mean" in ln for ln in lines), strat


def test_the_folder_layout_and_manifest(small):
    root, _ = small
    folder = root / "indpensim-v1"
    m = store.verify(folder)
    assert m["id"] == "pensim/indpensim-v1" and m["config"]["batches"] == 12
    assert m["seeds"] == list(range(1, 13))
    assert sorted(m["files"]) == sorted(["README.md", "trajectories.png"] + [
        f"data/{kind}-{s}.parquet" for kind in ("steps", "batches") for s in ("train", "validation", "test")])
    assert {"numpy", "numba", "pyarrow", "pendata"} <= set(m["package_versions"])
    # split by batch: every batch in exactly one split, all strategies in train
    parts = m["splits"]
    assert sorted(sum(parts.values(), [])) == m["seeds"]
    train = pq.read_table(folder / "data" / "batches-train.parquet")
    assert set(train.column("strategy").to_pylist()) == {"recipe", "operator", "apc", "fault"}
    for s in ("train", "validation", "test"):
        steps = pq.ParquetFile(folder / "data" / f"steps-{s}.parquet")
        assert steps.metadata.num_row_groups == len(parts[s])           # a row group per batch
        assert set(steps.read(columns=["batch"]).column("batch").to_pylist()) == set(parts[s])
    card = (folder / "README.md").read_text()
    assert card.startswith("---\n") and "configs:" in card and "| recipe |" in card
    assert (folder / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_load_dataset_reads_the_folder_as_it_is(small):
    import datasets

    root, _ = small
    folder = root / "indpensim-v1"
    steps = datasets.load_dataset(str(folder))
    assert set(steps) == {"train", "validation", "test"}
    assert sum(len(v) for v in steps.values()) == 12 * 1151
    batches = datasets.load_dataset(str(folder), "batches")
    assert sum(len(v) for v in batches.values()) == 12
    test = pendata.load("pensim/indpensim-v1", split="test", root=root)
    assert len(test) == len(steps["test"]) and test.column_names == steps["test"].column_names


def test_dense_arrays_with_time_stamps_and_metadata(small):
    root, _ = small
    a = pendata.arrays("pensim/indpensim", split="train", channels=["X", "P", "V"], root=root)
    n = len(store.read_manifest(root / "indpensim-v1")["splits"]["train"])
    assert a.values.shape == (n, 1151, 3) and a.values.dtype == np.float32
    assert np.allclose(a.t_h[:, 1] - a.t_h[:, 0], 0.2)
    assert list(a.batches["batch"]) == store.read_manifest(root / "indpensim-v1")["splits"]["train"]
    y = pq.read_table(root / "indpensim-v1" / "data" / "steps-train.parquet", columns=["batch", "P"])
    first = a.batches["batch"][0]
    p = np.asarray(y.column("P"))[np.asarray(y.column("batch")) == first]
    assert np.allclose(a.channel("P")[0], p.astype(np.float32))


@pytest.mark.parametrize("target", ["data/steps-train.parquet", "data/batches-test.parquet", "README.md",
                                    "trajectories.png", "manifest.json"])
def test_a_flipped_byte_in_any_file_fails_verify_naming_it(small, tmp_path, target):
    import shutil

    root, _ = small
    copy = tmp_path / "indpensim-v1"
    shutil.copytree(root / "indpensim-v1", copy)
    path = copy / target
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    r = run_main("pendata.cli", "verify", str(copy))
    assert r.returncode == 1
    assert target.split("/")[-1] in r.stderr, r.stderr
    assert run_main("pendata.cli", "verify", str(root / "indpensim-v1")).returncode == 0


def test_one_config_one_fingerprint_and_another_seed_another(tmp_path):
    cfg = GenerateConfig(batches=6)
    a = generate(cfg, tmp_path / "a", workers=1)
    b = generate(cfg, tmp_path / "b", workers=2)     # worker count does not change the content
    c = generate(GenerateConfig(batches=6, seed=1), tmp_path / "c", workers=1)
    assert a.manifest["fingerprint"] == b.manifest["fingerprint"]
    assert a.manifest["files"]["data/steps-train.parquet"] == b.manifest["files"]["data/steps-train.parquet"]
    assert c.manifest["fingerprint"] != a.manifest["fingerprint"]
    assert c.manifest["seeds"][0] == 1_000_001


def test_versions_reuse_a_built_config_and_bump_for_a_new_one(tmp_path):
    first = generate(GenerateConfig(batches=4, strategy="recipe"), tmp_path)
    again = generate(GenerateConfig(batches=4, strategy="recipe"), tmp_path)
    other = generate(GenerateConfig(batches=4, strategy="apc"), tmp_path)
    assert (first.id, again.id, other.id) == ("pensim/indpensim-v1", "pensim/indpensim-v1", "pensim/indpensim-v2")
    assert again.reused and not other.reused
    assert store.resolve("pensim/indpensim", tmp_path) == tmp_path / "indpensim-v2"
    r = run_main("pendata.cli", "list", "--root", str(tmp_path))
    assert r.returncode == 0 and "pensim/indpensim-v1" in r.stdout and "pensim/indpensim-v2" in r.stdout
    r = run_main("pendata.cli", "info", "pensim/indpensim-v1", "--root", str(tmp_path))
    assert r.returncode == 0 and "strategy recipe" in r.stdout and "fingerprint:" in r.stdout


@pytest.mark.parametrize("args, message", [
    (["--batches", "0"], "positive"),
    (["--batches", "-5"], "positive"),
    (["--strategy", "bogus"], "unknown strategy"),
    (["--split", "0.5,0.3,0.1"], "sum to 1"),
    (["--split", "0.9,0.1"], "three fractions"),
    (["--split", "1.2,-0.1,-0.1"], "non-negative"),
    (["--dt-minutes", "7"], "does not divide"),
    (["--name", "Bad Name"], "dataset name"),
    (["--workers", "0"], "at least 1"),
    (["--dt-minutes", "1e308"], "longer than the 230 h batch"),
    (["--address", "foo"], "needs --backend ray"),
])
def test_bad_input_gets_one_line_exit_2_and_writes_nothing(tmp_path, args, message):
    root = tmp_path / "root"
    r = run_main("pendata.cli", "generate", "--out", str(root), *args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not root.exists()


def test_roots_that_cannot_hold_datasets_are_refused(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    r = run_main("pendata.cli", "generate", "--batches", "2", "--out", str(foreign))
    assert r.returncode == 2 and "not a pendata dataset" in r.stderr
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    r = run_main("pendata.cli", "generate", "--batches", "2", "--out", str(a_file))
    assert r.returncode == 2 and "is a file" in r.stderr
    r = run_main("pendata.cli", "generate", "--batches", "2", "--out", str(a_file / "sub"))
    assert r.returncode == 2 and "not writable" in r.stderr
    r = run_main("pendata.cli", "generate", "--batches", "2", "--out", "/proc/pendata-root")
    assert r.returncode == 2 and "/proc/pendata-root" in r.stderr and "Traceback" not in r.stderr


def test_a_killed_build_leaves_a_resumable_partial_and_resume_finishes_it(tmp_path):
    root = tmp_path / "root"
    # two units (50 and 10 batches): killed as the first is done, the second (seconds of work) is not
    args = ["generate", "--batches", "60", "--out", str(root), "--workers", "1", "--quiet", "--strategy", "recipe"]
    proc = subprocess.Popen([sys.executable, "-m", "pendata.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    marker = root / ".indpensim-v1.partial" / "parts" / "unit-000000.done"
    deadline = time.time() + 120
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert marker.exists()
    names = sorted(p.name for p in root.iterdir())
    assert "indpensim-v1" not in names and ".indpensim-v1.partial" in names     # nothing looks complete
    assert "interrupted" in run("list", "--root", str(root)).stdout
    r = run(*args)
    assert r.returncode == 2 and "--resume" in r.stderr
    # a finished unit damaged afterwards (a truncated file) is redone, not assembled
    part = marker.with_name("unit-000000.steps.parquet")
    part.write_bytes(part.read_bytes()[:1000])
    r = run(*args, "--resume")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in root.iterdir()) == [".indpensim.lock", "indpensim-v1"]
    resumed = store.verify(root / "indpensim-v1")
    clean = generate(GenerateConfig(batches=60, strategy="recipe"), tmp_path / "clean", workers=1)
    assert resumed["fingerprint"] == clean.manifest["fingerprint"]


def test_a_concurrent_run_on_the_same_name_loses_cleanly(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    with store.name_lock(root, "indpensim"):
        r = run("generate", "--batches", "2", "--out", str(root))
    assert r.returncode == 1
    assert "another `pendata generate` is writing pensim/indpensim" in r.stderr and f"pid {os.getpid()}" in r.stderr
    assert sorted(p.name for p in root.iterdir()) == [".indpensim.lock"]
    assert run("generate", "--batches", "2", "--out", str(root), "--quiet").returncode == 0


def test_default_hundred_batch_dataset_has_indpensim_proportions(tmp_path):
    out = generate(GenerateConfig(), tmp_path)
    s = out.manifest["summary"]
    assert {k: v["batches"] for k, v in s["by_strategy"].items()} == {"recipe": 30, "operator": 30, "apc": 30,
                                                                        "fault": 10}
    assert s["batches_per_split"] == {"train": 80, "validation": 10, "test": 10}
    assert sum(s["step_rows"].values()) == 100 * 1151
    import datasets

    assert sum(len(v) for v in datasets.load_dataset(str(out.path)).values()) == 100 * 1151
    assert sorted(s["faults"]) == [str(i) for i in range(1, 9)] or sorted(s["faults"]) == list(range(1, 9))
    # APC holds PAA, so its yields are the highest and tightest (IndPenSim's PAT benefit)
    by = s["by_strategy"]
    assert by["apc"]["yield_mean_kg"] > by["recipe"]["yield_mean_kg"]
    assert by["apc"]["yield_std_kg"] < by["recipe"]["yield_std_kg"]


def test_config_validation_and_round_trip():
    cfg = GenerateConfig(batches=7, seed=3, strategy="fault", dt_minutes=24, raman=True, split=(0.5, 0.25, 0.25))
    assert GenerateConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    spec = GenerateSpec(cfg)
    assert [p.fault for p in spec.plans] == [1, 2, 3, 4, 5, 6, 7]
    assert len(spec.units()) == 1 and cfg.seeds[0] == 3_000_001
    for bad in (dict(batches=0), dict(seed=-1), dict(strategy="x"), dict(split=(1, 0)), dict(dt_minutes=0)):
        with pytest.raises(ConfigError):
            GenerateConfig(**bad)


def test_raman_datasets_store_spectra_and_apc_controls_from_the_estimate(tmp_path):
    import h5py

    out = generate(GenerateConfig(batches=3, strategy="apc", raman=True, split=(1.0, 0.0, 0.0)), tmp_path)
    folder = out.path
    assert "raman.h5" in store.verify(folder)["files"]
    with h5py.File(folder / "raman.h5") as h5:
        assert h5["intensity"].shape == (3, 1151, 2200) and h5["intensity"].dtype == np.float32
        assert h5["intensity"].compression == "gzip" and h5["intensity"].chunks[0] == 1
        assert list(h5["batch"][:]) == out.manifest["seeds"]
    b = pq.read_table(folder / "data" / "batches-train.parquet").to_pydict()
    assert all(0 < r < 40 for r in b["paa_estimate_rmse"])          # mg/L, PLS on the spectra
    steps = pq.read_table(folder / "data" / "steps-train.parquet", columns=["t_h", "PAA"]).to_pydict()
    late = np.asarray(steps["t_h"]) > 50
    assert abs(np.mean(np.asarray(steps["PAA"])[late]) - 1200) < 40
    assert out.manifest["summary"]["raman_paa_calibration_rmse"] < 40


def test_the_ray_backend_gives_the_local_fingerprint(tmp_path):
    # Ray is in the test extra: no skip, so a broken Ray path fails CI
    cfg = GenerateConfig(batches=60)
    ray_out = generate(cfg, tmp_path / "ray", backend="ray")
    local = generate(cfg, tmp_path / "local", workers=1)
    assert ray_out.manifest["fingerprint"] == local.manifest["fingerprint"]


def test_atomic_folder_replaces_whole_or_not_at_all(tmp_path):
    from pendata.store import atomic_folder

    target = tmp_path / "out"
    with atomic_folder(target) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (target / "a.txt").read_text() == "one"
    with pytest.raises(FileExistsError):
        with atomic_folder(target):
            pass
    with pytest.raises(RuntimeError):
        with atomic_folder(target, replace=True) as tmp:
            (tmp / "a.txt").write_text("half")
            raise RuntimeError("interrupted")
    assert (target / "a.txt").read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with atomic_folder(target, replace=True) as tmp:
        (tmp / "b.txt").write_text("two")
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError):
        with atomic_folder(tmp_path / "file", replace=True):
            pass


def test_check_writable_refuses_what_a_save_could_not_write(tmp_path):
    (tmp_path / "f").write_text("")
    store.check_writable(tmp_path / "new.json")
    store.check_writable(tmp_path / "a" / "b" / "model", folder=True)    # folders a save would create
    for target, folder, msg in ((tmp_path, False, "is a folder"), (tmp_path / "f", True, "is a file"),
                                (tmp_path / "no" / "x.json", False, "does not exist"),
                                (tmp_path / "f" / "x", True, "is not a folder"),
                                (Path("/proc/x.json"), False, "cannot write")):
        with pytest.raises(store.StoreError, match=msg):
            store.check_writable(target, folder=folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]         # the probes leave nothing behind


def test_a_resumed_build_redoes_a_unit_whose_files_no_longer_read(tmp_path):
    import pyarrow as pa

    from pendata.build import _part, _unit_intact, write_unit

    t = pa.table({"batch": [1, 1], "x": [0.5, 0.7]})
    spectra = np.zeros((1, 2, 3))
    for damage in ("none", "steps middle", "batches end", "empty spectra", "spectra missing"):
        parts = tmp_path / damage.replace(" ", "-")
        parts.mkdir()
        write_unit(parts, 0, t, t.slice(0, 1), spectra)
        write_unit(parts, 1, t, t.slice(0, 1), spectra)
        if damage == "steps middle":
            blob = bytearray(_part(parts, 1, "steps.parquet").read_bytes())
            blob[4:len(blob) // 2] = bytes(len(blob) // 2 - 4)
            _part(parts, 1, "steps.parquet").write_bytes(bytes(blob))
        elif damage == "batches end":
            _part(parts, 1, "batches.parquet").write_bytes(_part(parts, 1, "batches.parquet").read_bytes()[:20])
        elif damage == "empty spectra":
            _part(parts, 1, "raman.npy").write_bytes(b"")
        elif damage == "spectra missing":
            _part(parts, 1, "raman.npy").unlink()
        assert _unit_intact(parts, 0, raman=True)
        assert _unit_intact(parts, 1, raman=True) == (damage == "none"), damage
        assert _part(parts, 1, "done").exists() == (damage == "none")      # a damaged unit is computed again
