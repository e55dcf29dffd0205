import csv
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
# the suite runs in two pytest-xdist workers (pyproject's addopts): each worker, and each process it starts,
# takes one thread, and idle OpenMP threads sleep instead of spinning. The simulator's kernels and torch keep
# OpenMP workers that spin between parallel regions, a whole core each: two workers spinning on two cores slowed
# single tests up to 6x (a torch rollout test beside a UKF test: 128 s against 17 s)
if os.environ.get("PYTEST_XDIST_WORKER"):
    for var, value in (("OMP_NUM_THREADS", "1"), ("MKL_NUM_THREADS", "1"), ("OMP_WAIT_POLICY", "PASSIVE")):
        os.environ.setdefault(var, value)
# keep Hugging Face's dataset cache out of the user's home and apart between runs
os.environ["HF_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="pendata-hf-cache-")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def read_reference(seed: int) -> dict[str, np.ndarray]:
    """A PenSimPy 1.2.5 reference trajectory (copied into tests/data from the project's reference files)."""
    with open(DATA / f"seed{seed}_slow.csv") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


@pytest.fixture(scope="session")
def reference():
    return {s: read_reference(s) for s in (1, 2)}
