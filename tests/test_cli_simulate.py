"""`pendata simulate` run as a real command."""
import json
import subprocess
import sys

import h5py
import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from pendata import schema

from .inprocess import run_main

REQUIRED = ("batch t_h dt_h S DO2 X P V Wt pH T Fs Foil Fg pressure discharge Fw Fpaa Fa Fb Fc Fh CO2outgas O2 "
            "PAA NH3 viscosity X_offline P_offline PAA_offline NH3_offline viscosity_offline yield_kg").split()


def pendata(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "pendata.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_simulate_writes_parquet_and_prints_yields(tmp_path):
    out = tmp_path / "runs.parquet"
    r = pendata("simulate", "--seeds", "1,3-4", "--out", str(out))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["seed 1", "seed 3", "seed 4"]
    assert lines[0] == "seed 1: yield 3638.58 kg"
    pf = pq.ParquetFile(out)
    assert pf.metadata.num_rows == 3 * 1151 and pf.metadata.num_row_groups == 3
    table = pf.read()
    assert set(REQUIRED) <= set(table.column_names)
    assert tuple(table.column_names) == schema.NAMES
    assert table.schema.field("discharge").metadata[b"unit"] == b"L/h"
    batch = table.column("batch").to_numpy()
    y = table.column("yield_kg").to_numpy()
    assert float(lines[0].split()[3]) == pytest.approx(y[batch == 1].sum(), abs=0.005)


def test_simulate_csv_with_options_and_raman(tmp_path):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"Fs": [{"time": 3, "value": 8}, {"time": 230, "value": 90}]}))
    out = tmp_path / "runs.csv"
    r = pendata("simulate", "--seeds", "2", "--out", str(out), "--recipe", str(recipe), "--dt-minutes", "24",
                "--fault", "3", "--raman", "--no-paa-control")
    assert r.returncode == 0, r.stderr
    table = pacsv.read_csv(out)
    assert table.num_rows == 576
    fs = table.column("Fs").to_numpy()
    t = table.column("t_h").to_numpy()
    assert np.all(fs[(t > 4) & (t < 19)] == 90) and np.all(fs[(t > 20.1) & (t < 29.9)] == 2)
    with h5py.File(out.with_suffix(".raman.h5")) as h5:
        assert h5["intensity"].shape == (1, 576, 2200) and h5["intensity"].dtype == np.float32
        assert list(h5["batch"][:]) == [2]


def test_a_failing_batch_is_named_and_the_exit_code_says_so(tmp_path):
    recipe = tmp_path / "drain.json"
    recipe.write_text(json.dumps({"discharge": [{"time": 230, "value": 10000}]}))
    out = tmp_path / "runs.parquet"
    r = pendata("simulate", "--seeds", "1-2", "--out", str(out), "--recipe", str(recipe))
    assert r.returncode == 1
    assert "seed 1: FAILED at t = " in r.stdout and "seed 2: FAILED" in r.stdout
    failed = pq.read_table(out, columns=["failed"]).column("failed").to_numpy()
    assert failed.max() == 1 and failed.min() == 0


@pytest.mark.parametrize("args, message", [
    (["--seeds", "1", "--bogus"], "unrecognized arguments"),
    (["--seeds", "1,,2"], "malformed seed list"),
    (["--seeds", "5-3"], "runs backwards"),
    (["--seeds", "x"], "malformed seed list"),
    (["--seeds", "2,2"], "repeats seed 2"),
    (["--seeds", "-3"], "malformed seed list"),
    (["--seeds", "1", "--dt-minutes", "7"], "does not divide"),
    (["--seeds", "1", "--dt-minutes", "-12"], "must be positive"),
    (["--seeds", "1", "--dt-minutes", "nan"], "not a number"),
    (["--seeds", "1", "--fault", "9"], "faults are numbered"),
    (["--seeds", "1", "--recipe", "RECIPE:{\"Fs\": [{\"time\": 3, \"value\": -8}]}"], "outside"),
    (["--seeds", "1", "--recipe", "RECIPE:{\"Fs\": [{\"time\": 3, \"value\": NaN}]}"], "not finite"),
    (["--seeds", "1", "--recipe", "RECIPE:{\"Fq\": [{\"time\": 3, \"value\": 8}]}"], "unknown recipe channel"),
    (["--seeds", "1", "--recipe", "RECIPE:{\"Fs\": [{\"time\": 3"], "not valid JSON"),
    (["--seeds", "1", "--recipe", "missing.json"], "cannot read recipe"),
    (["--seeds", "1", "--recipe", "BYTES:\xff\xfe{"], "not UTF-8 text"),
    (["--seeds", "1", "--dt-minutes", "1e308"], "longer than the 230 h batch"),
])
def test_bad_input_gets_one_line_and_exit_2(tmp_path, args, message):
    out = tmp_path / "runs.parquet"
    args = list(args)
    for i, a in enumerate(args):
        if a.startswith("RECIPE:"):
            (tmp_path / "r.json").write_text(a[len("RECIPE:"):])
            args[i] = str(tmp_path / "r.json")
        elif a.startswith("BYTES:"):
            (tmp_path / "r.json").write_bytes(a[len("BYTES:"):].encode("latin-1"))
            args[i] = str(tmp_path / "r.json")
        elif a == "missing.json":
            args[i] = str(tmp_path / a)
    r = run_main("pendata.cli", "simulate", "--out", str(out), *args)
    assert r.returncode == 2
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.glob("*.partial")) == []


def test_bad_output_paths(tmp_path):
    r = run_main("pendata.cli", "simulate", "--seeds", "1", "--out", str(tmp_path / "x.txt"))
    assert r.returncode == 2 and ".parquet or .csv" in r.stderr
    r = run_main("pendata.cli", "simulate", "--seeds", "1", "--out", str(tmp_path / "nowhere" / "x.parquet"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    # the spectra's file is checked before anything is simulated: no rows without their spectra
    (tmp_path / "r.raman.h5").mkdir()
    r = run_main("pendata.cli", "simulate", "--seeds", "1", "--out", str(tmp_path / "r.parquet"), "--raman")
    assert r.returncode == 2 and "r.raman.h5 is a folder" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.raman.h5"]


def test_help_works_for_every_command():
    for args in (["--help"], ["simulate", "--help"]):
        r = run_main("pendata.cli", *args)
        assert r.returncode == 0 and "usage" in r.stdout


def test_all_three_console_scripts_answer():
    for mod in ("pendata.cli", "operators.cli", "policies.cli"):
        r = subprocess.run([sys.executable, "-m", mod, "--version"], capture_output=True, text=True)
        assert r.returncode == 0 and r.stdout.split()[-1] == "0.1.0"
