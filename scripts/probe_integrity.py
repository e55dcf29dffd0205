"""Probe the integrity of builds, loads and checkpoints end to end, as a careful user would (issue 19).

Runs the real commands in temporary folders: kills (SIGKILL, SIGINT), a full disk
and tampered files, and prints a table case -> result. Every row should read OK.

    python scripts/probe_integrity.py            # about two minutes on two cores
    python scripts/probe_integrity.py --keep     # keep the temporary folders (their path is printed)

A full disk is a real one where this process may mount a small tmpfs (root on
Linux); elsewhere it is simulated by a Parquet sink that raises ENOSPC once a
few kB are written (the table says which). Linux only (it reads /proc).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROWS: list[tuple[str, str, bool]] = []


def record(case: str, result: str, ok: bool) -> None:
    ROWS.append((case, result, ok))
    print(f"{'OK  ' if ok else 'FAIL'} {case}: {result}", file=sys.stderr, flush=True)


def cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendata.cli", *args], capture_output=True, text=True, **kw)


def one_line(text: str) -> bool:
    lines = text.strip().splitlines()
    return len(lines) == 1 and "Traceback" not in text and "Exception ignored" not in text


def short(text: str, n: int = 150) -> str:
    """A one-line message, its middle elided past ``n`` characters (paths are long)."""
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n // 3] + " ... " + text[-(2 * n) // 3:]


def children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


# ---------------------------------------------------------------- kill
def probe_kill(tmp: Path) -> None:
    from pendata import store
    from pendata.generate import GenerateConfig, generate

    root = tmp / "kill"
    args = ["generate", "--batches", "100", "--strategy", "recipe", "--workers", "2", "--out", str(root), "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "pendata.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    marker = root / ".indpensim-v1.partial" / "parts" / "unit-000000.done"
    deadline = time.time() + 180
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    helpers = children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(5)
    survivors = [p for p in helpers if alive(p)]
    for p in survivors:
        os.kill(p, signal.SIGKILL)
    record("SIGKILL generate --workers 2 after its first unit: helpers alive 5 s later",
           f"{len(survivors)} of {len(helpers)} (pool workers, resource tracker)", not survivors and len(helpers) >= 2)
    names = sorted(p.name for p in root.iterdir())
    record("  ... what the root holds", ", ".join(names), "indpensim-v1" not in names)
    r = cli(*args, "--resume")
    clean = generate(GenerateConfig(batches=100, strategy="recipe"), tmp / "kill-clean", workers=1)
    same = r.returncode == 0 and store.verify(root / "indpensim-v1")["fingerprint"] == clean.manifest["fingerprint"]
    record("  ... --resume", "the clean build's fingerprint" if same else f"exit {r.returncode}: {r.stderr.strip()}",
           same)

    root = tmp / "sigint"
    args = ["generate", "--batches", "60", "--strategy", "recipe", "--workers", "1", "--out", str(root), "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "pendata.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    marker = root / ".indpensim-v1.partial" / "parts" / "unit-000000.done"
    while not marker.exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    record("SIGINT generate after its first unit", f"exit {proc.returncode}: {err.strip()}",
           proc.returncode == 130 and one_line(err) and "--resume" in err and not (root / "indpensim-v1").exists())

    r = cli("simulate", "--seeds", "1-100000", "--out", str(tmp / "many.parquet"))
    record("simulate --seeds 1-100000 --out X.parquet", f"exit {r.returncode}: {r.stderr.strip()}",
           r.returncode == 2 and one_line(r.stderr) and "at most 10000" in r.stderr
           and not (tmp / "many.parquet").exists())
    out = tmp / "many.csv"
    proc = subprocess.Popen([sys.executable, "-m", "pendata.cli", "simulate", "--seeds", "1-100000", "--out",
                             str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = []
    t0 = time.time()
    while time.time() - t0 < 40 and proc.poll() is None:
        samples.append((time.time() - t0, rss_mb(proc.pid)))
        time.sleep(0.25)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    early = max([m for t, m in samples if t < 15] or [0.0])
    late = max([m for t, m in samples if t >= 15] or [0.0])
    record("simulate --seeds 1-100000 --out X.csv: peak resident memory, first 15 s vs the next 25 s",
           f"{early:.0f} MB vs {late:.0f} MB (streamed)", 0 < late <= early * 1.05 + 10)
    left = sorted(p.name for p in tmp.iterdir() if p.name.startswith(".many") or p.name.startswith("many"))
    record("  ... then SIGINT", f"exit {proc.returncode}, files left: {left or 'none'}",
           proc.returncode == 130 and not left)


# ---------------------------------------------------------------- disk full
def _mount(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or not sys.platform.startswith("linux"):
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", str(path)], capture_output=True)


_SIMULATED_FULL = """
import errno, sys
import pyarrow.parquet as pq
class Full:
    def __init__(self, path):
        self.fh, self.n, self.closed = open(path, "wb"), 0, False
    def write(self, b):
        self.n += len(b)
        if self.n > 100000:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.fh.write(b)
    def flush(self): pass
    def tell(self): return self.n
    def close(self): self.fh.close(); self.closed = True
    def writable(self): return True
    def seekable(self): return False
init = pq.ParquetWriter.__init__
def full_init(self, where, *a, **k):
    init(self, Full(str(where)) if "/build/data/" in str(where) or str(where).endswith(".partial") else where, *a, **k)
pq.ParquetWriter.__init__ = full_init
from pendata.cli import main
sys.exit(main(sys.argv[1:]))
"""


def probe_disk_full(tmp: Path) -> None:
    from pendata import store
    from pendata.generate import GenerateConfig, generate

    mnt = tmp / "small-disk"
    real = _mount(mnt, 9 * 1024)          # 20 batches: ~6 MB of finished units fit, the assembled copy does not
    how = "tmpfs of 9 MB" if real else "simulated ENOSPC"
    try:
        root = mnt / "root"
        args = ["generate", "--batches", "20", "--strategy", "recipe", "--workers", "1", "--out", str(root), "--quiet"]
        r = cli(*args) if real else subprocess.run([sys.executable, "-c", _SIMULATED_FULL, *args],
                                                       capture_output=True, text=True)
        partial = root / ".indpensim-v1.partial"
        ok = (r.returncode == 1 and one_line(r.stderr) and "no space left on device" in r.stderr.lower()
              and "--resume" in r.stderr and "damaged" not in r.stderr and partial.is_dir()
              and not (partial / "build").exists())
        record(f"disk full while assembling generate ({how})", f"exit {r.returncode}: {r.stderr.strip()}", ok)
        if real:
            subprocess.run(["mount", "-o", "remount,size=64m", str(mnt)], capture_output=True)
        r = cli(*args, "--resume")
        clean = generate(GenerateConfig(batches=20, strategy="recipe"), tmp / "full-clean", workers=1)
        same = r.returncode == 0 and store.verify(root / "indpensim-v1")["fingerprint"] == clean.manifest["fingerprint"]
        record("  ... space freed, --resume", "the clean build's fingerprint" if same else
               f"exit {r.returncode}: {r.stderr.strip()}", same)
    finally:
        if real:
            _umount(mnt)

    mnt = tmp / "tiny-disk"
    real = _mount(mnt, 512)
    how = "tmpfs of 512 kB" if real else "simulated ENOSPC"
    try:
        out = mnt / "runs.parquet"
        args = ["simulate", "--seeds", "1-8", "--out", str(out), "--quiet"]
        r = cli(*args) if real else subprocess.run([sys.executable, "-c", _SIMULATED_FULL, *args],
                                                       capture_output=True, text=True)
        left = sorted(p.name for p in mnt.iterdir())
        record(f"disk full during simulate ({how})", f"exit {r.returncode}: {r.stderr.strip()}; files left: "
               f"{left or 'none'}", r.returncode == 1 and one_line(r.stderr) and "no space left" in r.stderr
               and not left)
    finally:
        if real:
            _umount(mnt)


# ---------------------------------------------------------------- tamper
def _bump(path: Path) -> float:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    x = t.column("X").to_numpy().copy()
    x[5] += 1.0
    t = t.set_column(t.column_names.index("X"), "X", pa.array(x))
    pq.write_table(t, path, row_group_size=1151, compression="zstd")
    return float(x[5])


def probe_tamper(tmp: Path) -> None:
    import numpy as np

    import pendata
    from pendata import store
    from pendata.generate import GenerateConfig, generate

    root = tmp / "tamper"
    folder = generate(GenerateConfig(batches=4), root).path
    rel = "data/steps-train.parquet"
    pendata.load("pensim/indpensim-v1", split="train", root=root)           # the datasets cache is warm
    new = _bump(folder / rel)
    r = cli("verify", str(folder))
    record("a value changed in place: verify", f"exit {r.returncode}: {r.stderr.strip()}",
           r.returncode == 1 and one_line(r.stderr) and "steps-train.parquet" in r.stderr)
    refused = []
    for loader in (pendata.load, pendata.arrays):
        try:
            loader("pensim/indpensim-v1", split="train", root=root)
        except store.StoreError:
            refused.append(loader.__name__)
    record("  ... load and arrays", f"refused by {', '.join(refused) or 'neither'}", len(refused) == 2)

    m = store.read_manifest(folder)
    m["files"][rel] = store.sha256_file(folder / rel)
    store.write_manifest(folder, m)                       # the manifest re-sealed: only the fingerprint can tell
    r = cli("verify", str(folder))
    record("  ... and the manifest re-sealed: verify", f"exit {r.returncode}: {r.stderr.strip()}",
           r.returncode == 1 and "fingerprint" in r.stderr and one_line(r.stderr))
    loaded = pendata.load("pensim/indpensim-v1", split="train", root=root)[5]["X"]
    arr = pendata.arrays("pensim/indpensim-v1", split="train", channels=["X"], dtype=np.float64, root=root)
    record("  ... load vs arrays", f"{loaded:.6g} vs {arr.values[0, 5, 0]:.6g} (on disk {new:.6g})",
           loaded == arr.values[0, 5, 0] == new)
    r = cli("variant", str(folder), "--resample", "24min", "--out", str(root), "--quiet")
    built = sorted(p.name for p in root.iterdir() if not p.name.startswith(".indpensim.lock"))
    record("  ... variant of it", f"exit {r.returncode}: {short(r.stderr)}; root holds {', '.join(built)}",
           r.returncode == 2 and "fingerprint" in r.stderr and built == ["indpensim-v1"])

    from operators.zoo import zoo_root
    folder = generate(GenerateConfig(batches=4, split=(0.75, 0.0, 0.25)), tmp / "ck-data").path   # a test split
    ck = tmp / "fno"
    shutil.copytree(zoo_root() / "fno-pensim-v1", ck)
    blob = bytearray((ck / "model.safetensors").read_bytes())
    blob[-5] ^= 0x01
    (ck / "model.safetensors").write_bytes(bytes(blob))
    r = subprocess.run([sys.executable, "-m", "operators.cli", "benchmark", "--dataset", str(folder), "--models",
                        str(ck)], capture_output=True, text=True)
    record("a weight of fno-pensim-v1 flipped: operators benchmark", f"exit {r.returncode}: {short(r.stderr)}",
           r.returncode == 2 and "sha256" in r.stderr and one_line(r.stderr))
    from safetensors.torch import load_file, save_file
    t = load_file(str(zoo_root() / "fno-pensim-v1" / "model.safetensors"))
    name = sorted(t)[0]
    t[name] = t[name].clone().fill_(float("nan"))
    save_file(t, str(ck / "model.safetensors"))
    cfg = json.loads((ck / "config.json").read_text())
    cfg["weights_sha256"] = store.sha256_file(ck / "model.safetensors")
    (ck / "config.json").write_text(json.dumps(cfg))
    r = subprocess.run([sys.executable, "-m", "operators.cli", "benchmark", "--dataset", str(folder), "--models",
                        str(ck)], capture_output=True, text=True)
    record("  ... NaN weights, hash re-sealed", f"exit {r.returncode}: {short(r.stderr)}",
           r.returncode == 2 and "not finite" in r.stderr and one_line(r.stderr))
    cfg["stats"] = "x"
    (ck / "config.json").write_text(json.dumps(cfg))
    r = subprocess.run([sys.executable, "-m", "operators.cli", "benchmark", "--dataset", str(folder), "--models",
                        str(ck)], capture_output=True, text=True)
    record("  ... stats a string", f"exit {r.returncode}: {short(r.stderr)}",
           r.returncode == 2 and "stats" in r.stderr and one_line(r.stderr))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keep", action="store_true", help="keep the temporary folders")
    args = p.parse_args()
    if not Path("/proc/self/stat").exists():
        print("probe_integrity: needs Linux (/proc)", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="pendata-probe-"))
    os.environ["HF_DATASETS_CACHE"] = str(tmp / "hf-cache")
    t0 = time.time()
    try:
        for probe in (probe_kill, probe_disk_full, probe_tamper):
            probe(tmp)
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    width = max(len(c) for c, _, _ in ROWS)
    print(f"| {'case':<{width}} | result | |")
    print(f"|{'-' * (width + 2)}|---|---|")
    for case, result, ok in ROWS:
        print(f"| {case:<{width}} | {result.replace('|', '/')} | {'OK' if ok else 'FAIL'} |")
    bad = sum(not ok for _, _, ok in ROWS)
    print(f"\n{len(ROWS) - bad} of {len(ROWS)} OK in {time.time() - t0:.0f} s")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
