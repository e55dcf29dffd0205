"""Independent jobs here or as Ray tasks: the one place the toolkit talks to Ray.

``pendata generate --backend ray`` computes its units through :func:`ray_map`;
the research scripts (``scripts/agents.py``, ``scripts/compare_families.py``)
run their independent (method, seed) or (family, seed) jobs through
:func:`run_jobs`. A job must be a pure function of its arguments (every
seed and thread count among them), so the Ray run gives what the local one
gives. With ``address`` the tasks go to a running cluster (``ray start
--head`` or ``ray://host:10001``); files a job writes must then lie on a
filesystem every node sees.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

BACKENDS = ("local", "ray")


def set_threads(n: int, kernels: int | None = None) -> None:
    """``n`` threads for torch's operations and for the simulator's kernels (numba, capped at its maximum);
    ``kernels``: the kernels' own count instead (a job alone on the machine whose torch work keeps one thread).

    Both share one OpenMP runtime: a job that gives torch 1 thread but leaves the kernels at every CPU keeps an
    OpenMP worker spinning between the plant's steps, a whole core of each job (two such jobs on two cores slow
    each other down; ``scripts/bench_threads.py`` measures by how much). The kernels' batches are independent,
    so the results do not depend on ``n``.
    """
    import numba
    import torch

    n = max(1, int(n))
    k = n if kernels is None else max(1, int(kernels))
    torch.set_num_threads(n)
    numba.set_num_threads(min(k, numba.config.NUMBA_NUM_THREADS))


class BackendError(ValueError):
    """An unknown backend, or Ray asked for but not installed."""


def check_backend(backend: str, address: str | None = None) -> None:
    """Refuse, with a one-line reason, a backend this install cannot run."""
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r} (choose {' or '.join(BACKENDS)})")
    if address is not None and backend != "ray":
        raise BackendError(f"--address {address}: a Ray cluster address needs --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401  (only whether it is installed)
        except ImportError:
            raise BackendError("--backend ray needs Ray: pip install -e '.[distributed]'") from None


def ray_map(fn: Callable, calls: Sequence[tuple], address: str | None = None, num_cpus: float = 1,
            limit: int | None = None, log_to_driver: bool = False) -> Iterator[tuple[int, object]]:
    """``(i, fn(*calls[i]))`` as Ray tasks finish (any order), at most ``limit`` in flight (default twice the
    cluster's CPUs). An argument object shared by several calls (the same Python object, e.g. one spec) goes
    into Ray's object store once. Starts a local Ray instance, or joins ``address``, unless one is running; shuts down
    what it started. A task's exception is raised here."""
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=log_to_driver, include_dashboard=False)
    try:
        remote = ray.remote(num_cpus=num_cpus)(fn)
        limit = limit or max(2, int(ray.cluster_resources().get("CPU", 2)) * 2)
        stored: dict[int, object] = {}

        def put(a):
            if a is None or isinstance(a, (bool, int, float, str)):
                return a
            if id(a) not in stored:
                stored[id(a)] = ray.put(a)
            return stored[id(a)]

        queue = list(enumerate(calls))
        inflight: dict = {}
        while queue or inflight:
            while queue and len(inflight) < limit:
                i, args = queue.pop(0)
                inflight[remote.remote(*map(put, args))] = i
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                yield inflight.pop(ref), ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()


def run_jobs(fn: Callable, calls: Sequence[tuple], backend: str = "local", address: str | None = None,
             num_cpus: float = 1) -> list:
    """``[fn(*c) for c in calls]``: one after another in this process, or as Ray tasks (in parallel, each
    asking for ``num_cpus``, their output shown here); the results in the order of ``calls`` either way."""
    check_backend(backend, address)
    if backend == "local":
        return [fn(*c) for c in calls]
    out: list = [None] * len(calls)
    for i, r in ray_map(fn, calls, address, num_cpus=num_cpus, log_to_driver=True):
        out[i] = r
    return out
