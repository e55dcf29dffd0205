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


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(The agents' tests, test_method and test_hybrid: one per module.) A tiny dataset and a small MLP world model trained on it (1 epoch): a model with the real contract."""
    from operators.train import TrainConfig, train
    from pendata.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("method")
    ds = generate(GenerateConfig(batches=6, split=(0.5, 0.25, 0.25)), root / "datasets").path
    model, _ = train(ds, TrainConfig(family="mlp", epochs=1, samples_per_epoch=256, val_samples=128, rollout_steps=2,
                                     batch_size=64, hyper=(("hidden", 16),)), log=lambda s: None)
    model.save(root / "wm")
    return {"root": root, "dataset": ds, "model_dir": root / "wm", "model": model}
