"""Where the main job's rollouts run: local worker processes (the default) or a Ray cluster.

A backend maps a function over jobs and yields the results in the jobs' order, so that the one
writer, the driver, stores each finished episode as it comes (resumable: a killed driver loses no
finished episode, and a rerun redoes only what is missing); `submit` runs one call as a task (the main
job prepares the next object that way: deformation, transfer and IK while the rollouts run).

- `local`: the driver itself with one worker, else that many spawned processes.
- `ray`: one Ray task per job. With no address a local Ray cluster is started for the run, `workers`
  CPUs, no dashboard, no usage statistics, nothing reached outside the machine; with an address
  (HOST:PORT or "auto") the run joins that cluster. A task whose worker dies is retried by Ray
  (RAY_TASK_RETRIES times); its result is written once, by the driver.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import socket
from concurrent.futures import Future, ProcessPoolExecutor

from .errors import SlipdiffError

BACKENDS = ("local", "ray")
RAY_TASK_RETRIES = 3
CONNECT_TIMEOUT = 10.0  # s to reach a Ray cluster's address before giving up


class LocalBackend:
    """The driver process, or `workers` spawned processes."""

    name = "local"

    def __init__(self, workers: int):
        self.workers = workers
        self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) if workers > 1 else None

    def map(self, fn, jobs: list):
        return self._pool.map(fn, jobs) if self._pool is not None else map(fn, jobs)

    def submit(self, fn, *args) -> Future:
        if self._pool is None:
            return run_now(fn, *args)
        # the result comes back as plain pickled bytes: torch sends tensors between processes through
        # shared memory otherwise, which the worker may reuse before the driver reads them
        sent = self._pool.submit(_pickled, fn, *args)
        out = Future()
        sent.add_done_callback(lambda f: out.set_exception(f.exception()) if f.exception() else
                               out.set_result(pickle.loads(f.result())))
        return out

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


class RayBackend:
    """Ray tasks on a local cluster started for the run, or on the cluster at `address`."""

    name = "ray"

    def __init__(self, workers: int, address: str | None = None):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise SlipdiffError("--backend ray needs the 'ray' package (pip install 'slipdiff[ray]')") from None
        if address not in (None, "auto"):
            _reachable(address)
        options = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        try:
            if address is None:
                ray.init(num_cpus=workers, **options)
            else:
                ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise SlipdiffError(f"cannot join the Ray cluster at {address}: {str(exc).splitlines()[0]}") from None
        self._ray = ray
        self.workers = int(ray.cluster_resources().get("CPU", workers))
        self._remote = {}

    def _task(self, fn):
        if fn not in self._remote:
            self._remote[fn] = self._ray.remote(max_retries=RAY_TASK_RETRIES)(fn)
        return self._remote[fn]

    def map(self, fn, jobs: list):
        refs = [self._task(fn).remote(job) for job in jobs]
        return (self._ray.get(ref) for ref in refs)

    def submit(self, fn, *args) -> Future:
        return self._task(fn).remote(*args).future()

    def shutdown(self) -> None:
        self._ray.shutdown()


def _pickled(fn, *args) -> bytes:
    return pickle.dumps(fn(*args))


def run_now(fn, *args) -> Future:
    """`fn(*args)` run here and now, as a finished future."""
    done = Future()
    done.set_result(fn(*args))
    return done


def _reachable(address: str) -> None:
    """A one-line error, within CONNECT_TIMEOUT, when nothing listens at HOST:PORT."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SlipdiffError(f"--address must be HOST:PORT or auto, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise SlipdiffError(f"cannot reach the Ray cluster at {address} within {CONNECT_TIMEOUT:g} s ({exc}); "
                            "start it with `ray start --head` or check the address") from None


def open_backend(name: str, workers: int, address: str | None = None):
    """The backend `name` (BACKENDS) with `workers` workers (a joined Ray cluster: all of its CPUs)."""
    if name not in BACKENDS:
        raise SlipdiffError(f"unknown --backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if address is not None and name != "ray":
        raise SlipdiffError("--address is for --backend ray")
    return RayBackend(workers, address) if name == "ray" else LocalBackend(workers)
