"""`pendata variant`: resampling, irregular sampling, Kalman estimates."""
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pendata
from pendata import store
from pendata.generate import GenerateConfig, generate
from pendata.variants import make_variant

from .inprocess import run_main


def run(*args):
    return subprocess.run([sys.executable, "-m", "pendata.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("vroot")
    # seed 11: batches the estimator was never tuned on
    generate(GenerateConfig(batches=8, seed=11), r)
    return r


def _steps(folder):
    return pa.concat_tables([pq.read_table(p) for p in sorted((folder / "data").glob("steps-*.parquet"))])


def _batches(folder):
    return pa.concat_tables([pq.read_table(p) for p in sorted((folder / "data").glob("batches-*.parquet"))],
                            promote_options="default")


def test_six_minute_variant_resimulates_within_half_a_percent(root):
    out = make_variant("pensim/indpensim-v1", "resample", root, dt_minutes=6.0)
    assert out.id == "pensim/indpensim-6min-v1"
    m = store.verify(out.path)
    assert m["parent"]["id"] == "pensim/indpensim-v1"
    assert m["parent"]["fingerprint"] == store.read_manifest(root / "indpensim-v1")["fingerprint"]
    assert m["summary"]["resample_mode"] == "resimulate"
    b = _batches(out.path).to_pydict()
    assert np.all(np.abs(np.asarray(b["yield_diff_pct"])) < 0.5)     # measured: ~0.01 %
    steps = _steps(out.path)
    assert steps.num_rows == 8 * 2301
    assert np.allclose(np.asarray(steps.column("dt_h"))[1:2301], 0.1)
    assert "yield difference" in (out.path / "README.md").read_text().lower() or \
        "yield against the parent" in (out.path / "README.md").read_text().lower()


def test_coarser_variant_decimates_the_very_same_batches(root):
    out = make_variant("pensim/indpensim-v1", "resample", root, dt_minutes=60.0)
    assert out.manifest["summary"]["resample_mode"] == "decimate"
    coarse = _steps(out.path).to_pydict()
    fine = _steps(root / "indpensim-v1").to_pydict()
    b = 11_000_001
    cb, fb = np.asarray(coarse["batch"]) == b, np.asarray(fine["batch"]) == b
    ct = np.asarray(coarse["t_h"])[cb]
    assert np.allclose(ct, np.arange(231))
    for c in ("X", "P", "V", "T"):
        assert np.array_equal(np.asarray(coarse[c])[cb], np.asarray(fine[c])[fb][::5])
    # yields are sums (so the batch yield is unchanged), inputs are interval means
    assert np.sum(np.asarray(coarse["yield_kg"])[cb]) == pytest.approx(np.sum(np.asarray(fine["yield_kg"])[fb]))
    fs = np.asarray(fine["Fs"])[fb]
    assert np.asarray(coarse["Fs"])[cb][3] == pytest.approx(np.mean(fs[11:16]))
    # every regular assay survives, on the next coarse row, with its sample time
    assert np.isfinite(np.asarray(coarse["X_offline"])[cb]).sum() == np.isfinite(np.asarray(fine["X_offline"])[fb]).sum()
    # `pendata info` names a variant's parent and transform
    r = run("info", out.id, "--root", str(root))
    assert r.returncode == 0, r.stderr
    assert "parent: pensim/indpensim-v1 (pendata variant --resample 60min)" in r.stdout
    assert "config: dt_minutes 60.0" in r.stdout and "rows per batch: 231" in r.stdout


@pytest.fixture(scope="module")
def irregular(root):
    return make_variant("pensim/indpensim-v1", "irregular", root, seed=5)


def test_irregular_variant_has_jittered_rows_noise_and_late_uneven_assays(root, irregular):
    steps = _steps(irregular.path).to_pydict()
    bcol = np.asarray(steps["batch"])
    sel = bcol == bcol[0]
    dt = np.asarray(steps["dt_h"])[sel][1:]
    assert dt.min() > 0 and dt.std() > 0.02 and 0.15 < dt.mean() < 0.25      # irregular, about 12 min
    assert np.asarray(steps["t_h"])[sel][-1] == pytest.approx(230.0)
    for c in ("DO2", "pH", "T", "O2"):
        noise = np.asarray(steps[c])[sel] - np.asarray(steps[f"{c}_true"])[sel]
        assert 0 < np.std(noise)
    off = np.asarray(steps["offline_t_h"])[sel]
    t = np.asarray(steps["t_h"])[sel]
    k = np.nonzero(np.isfinite(off))[0]
    assert 12 <= k.size <= 30
    delay = t[k] - off[k]
    assert delay.min() >= 1.0 - 1e-9 and delay.max() <= 4.5
    gaps = np.diff(off[k])
    assert gaps.min() >= 8.0 - 1e-6 and gaps.max() <= 16.0 + 1e-6
    card = (irregular.path / "README.md").read_text()
    assert "sensor noise" in card and "| DO2 |" in card


def test_nothing_downstream_assumes_a_fixed_dt(irregular):
    a = pendata.arrays(str(irregular.path), channels=["X", "P", "dt_h"])
    assert a.values.shape[0] == 8 and len(set(a.lengths.tolist())) > 1     # batches of different lengths
    dt = np.diff(a.t_h, axis=1)
    assert np.nanstd(dt) > 0.02
    last = a.lengths - 1
    assert np.allclose(a.t_h[np.arange(8), last], 230.0)
    assert np.isnan(a.values[np.argmin(a.lengths), -1, 0])   # NaN-padded, never stretched


def _pooled(summary, c):
    return summary["kalman"]["all batches"][c]


def test_ukf_beats_the_held_assay_with_calibrated_intervals(root):
    out = make_variant("pensim/indpensim-v1", "kalman", root, method="ukf", smooth=True)
    s = out.manifest["summary"]
    x, p = _pooled(s, "X"), _pooled(s, "P")
    # on these never-tuned batches: X 5.1x, P 2.7x (two of eight batches sit on IndPenSim's
    # 2400 mg/L PAA growth switch); 95 % intervals cover 0.95 and 0.98
    assert x["ratio"] >= 3.0 and x["coverage95"] >= 0.90, x
    assert p["ratio"] >= 2.0 and p["coverage95"] >= 0.90, p
    # the RTS smoother halves P's error; for X it is about level with the filter
    assert p["smooth_rmse"] < p["rmse"] and x["smooth_rmse"] < 1.3 * x["rmse"]
    assert min(x["smooth_coverage95"], p["smooth_coverage95"]) >= 0.85
    steps = _steps(out.path)
    for c in ("X_hat", "X_std", "P_hat", "S_hat", "S_std", "PAA_hat", "X_smooth", "X_smooth_std"):
        assert c in steps.column_names
    card = (out.path / "README.md").read_text()
    assert "naive RMSE" in card and "coverage" in card


def test_ukf_on_the_irregular_variant(root, irregular):
    out = make_variant(irregular.id, "kalman", root, method="ukf")
    assert out.manifest["parent"]["id"] == irregular.id
    x, p = _pooled(out.manifest["summary"], "X"), _pooled(out.manifest["summary"], "P")
    # noisy, uneven, late assays: X stays far ahead; P gains less (measured 2.4-3.3x)
    assert x["ratio"] >= 3.0 and x["coverage95"] >= 0.90
    assert p["ratio"] >= 2.0 and p["coverage95"] >= 0.90


def test_ekf_runs_and_beats_the_held_assay(root):
    out = make_variant("pensim/indpensim-v1", "kalman", root, method="ekf")
    assert _pooled(out.manifest["summary"], "X")["ratio"] >= 3.0


@pytest.mark.parametrize("args, message", [
    ([], "exactly one transform"),
    (["--resample", "6min", "--irregular"], "one transform at a time"),
    (["--resample", "7min"], "does not divide"),
    (["--resample", "fast"], "expected a rate"),
    (["--kalman", "pf"], "invalid choice"),
    (["--irregular", "--dropout", "0.9"], "--dropout"),
    (["--irregular", "--seed", "-1"], "--seed -1: must be an integer"),
    (["--resample", "6min", "--workers", "0"], "--workers 0: must be at least 1"),
])
def test_bad_variant_input_is_one_line_exit_2_and_writes_nothing(root, args, message):
    before = sorted(p.name for p in root.iterdir())
    r = run_main("pendata.cli", "variant", "pensim/indpensim-v1", "--out", str(root), *args)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert sorted(p.name for p in root.iterdir()) == before


def test_sources_that_cannot_be_used(root, tmp_path):
    r = run_main("pendata.cli", "variant", str(tmp_path), "--out", str(root), "--resample", "6min")
    assert r.returncode == 2 and "not a dataset" in r.stderr
    r = run_main("pendata.cli", "variant", "pensim/nothing-v1", "--out", str(root), "--resample", "6min")
    assert r.returncode == 2 and "no dataset" in r.stderr
    # a dataset without the online measurements cannot be filtered
    fake = tmp_path / "fake-v1"
    (fake / "data").mkdir(parents=True)
    steps = pq.read_table(root / "indpensim-v1" / "data" / "steps-train.parquet").drop_columns(["DO2", "O2"])
    pq.write_table(steps, fake / "data" / "steps-train.parquet")
    pq.write_table(pq.read_table(root / "indpensim-v1" / "data" / "batches-train.parquet"),
                   fake / "data" / "batches-train.parquet")
    m = store.read_manifest(root / "indpensim-v1")
    m["files"] = store.file_table(fake, ["data/steps-train.parquet", "data/batches-train.parquet"])
    m["seeds"] = [b for b in m["seeds"] if b in m["splits"]["train"]]   # a consistent dataset: it passes verify
    m["fingerprint"] = store.content_fingerprint(fake, m)
    store.write_manifest(fake, m)
    out = tmp_path / "out"
    r = run_main("pendata.cli", "variant", str(fake), "--out", str(out), "--kalman", "ukf")
    assert r.returncode == 2 and "lacks the column(s) DO2, O2" in r.stderr
    assert not out.exists()


def test_decimation_carries_the_spectra_of_the_kept_rows(tmp_path):
    import h5py

    parent = generate(GenerateConfig(batches=2, strategy="recipe", raman=True, split=(1.0, 0.0, 0.0)), tmp_path)
    out = make_variant(parent.id, "resample", tmp_path, dt_minutes=60.0)
    with h5py.File(parent.path / "raman.h5") as a, h5py.File(out.path / "raman.h5") as b:
        assert b["intensity"].shape == (2, 231, 2200)
        assert np.array_equal(b["intensity"][1], a["intensity"][1][::5])


def test_a_damaged_parent_table_is_one_line(root, tmp_path):
    import shutil

    for damage in ("end cut off", "middle overwritten"):
        parent = tmp_path / damage.replace(" ", "-") / "damaged-v1"
        shutil.copytree(root / "indpensim-v1", parent)
        steps = parent / "data" / "steps-train.parquet"
        blob = bytearray(steps.read_bytes())
        if damage == "end cut off":            # pyarrow: ArrowInvalid
            blob = blob[:2000]
        else:                                  # pyarrow: OSError with a two-line message
            blob[8:400] = bytes(392)
        steps.write_bytes(bytes(blob))
        r = run_main("pendata.cli", "variant", str(parent), "--out", str(tmp_path / damage.replace(" ", "-") / "out"),
                "--resample", "24min")
        # the parent is verified before it is read: its damaged table is named, nothing is derived
        assert r.returncode == 2 and "fails verification" in r.stderr and "steps-train.parquet" in r.stderr, \
            (damage, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
