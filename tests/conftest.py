import csv
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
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
