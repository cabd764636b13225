"""Where the main job's rollouts run: local worker processes (the default) or a Ray cluster.

A backend maps a function over jobs and yields the results in the jobs' order, so that the one
writer, the driver, stores each finished episode as it comes (resumable: a killed driver loses no
finished episode, and a rerun redoes only what is missing); `submit` runs one call as a task (the main
job prepares the next object that way: deformation, transfer and IK while the rollouts run).

- `local`: the driver itself with one worker, else that many processes forked from a fork server
  that has imported what the tasks need once (WORKER_PRELOAD), each running torch in one thread, at a
  lower priority than the driver (WORKER_NICENESS). The fork server starts importing when the backend
  is made (or earlier: `start_fork_server`), about 8 s, and `submit` returns at once meanwhile, so
  that the driver can do work of its own as a worker would (`run_here`) while the workers start.
- `ray`: one Ray task per job. With no address a local Ray cluster is started for the run, `workers`
  CPUs, no dashboard, no usage statistics, nothing reached outside the machine; with an address
  (HOST:PORT or "auto") the run joins that cluster. A task whose worker dies is retried by Ray
  (RAY_TASK_RETRIES times); its result is written once, by the driver.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import socket
import sys
import tempfile
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor

from .defaults import BACKENDS
from .errors import SlipdiffError

RAY_TASK_RETRIES = 3
CONNECT_TIMEOUT = 10.0  # s to reach a Ray cluster's address before giving up
# What a local worker needs for the main job's tasks, imported once by the fork server that the workers
# are forked from (about 7 core-seconds: torch, roma's torch._dynamo, trimesh, mujoco), not by each
# spawned worker again
WORKER_PRELOAD = ("slipdiff.sim.validate", "slipdiff.pipeline")
# Local workers share the cores with the driver, the one writer, whose backlog is the run's tail (the
# rollouts done, the writer still at work): niced, they take what the driver leaves
WORKER_NICENESS = 5
_GCS_REFUSAL = "Failed to get cluster ID from GCS server: "  # what Ray's C++ client logs of a failed join, and why
_TOKEN_HINT = ("; a cluster started by `ray start` has token authentication on: set RAY_AUTH_MODE=token "
               "(the token is in the head's ~/.ray/auth_token)")


class LocalBackend:
    """The driver process, or `workers` processes forked from a fork server that has imported
    WORKER_PRELOAD (a clean process: no threads, no GL context, unlike the driver)."""

    name = "local"

    def __init__(self, workers: int):
        self.workers = workers
        self._pool = self._sender = None
        if workers > 1:
            # the driver's environment as it is now: the fork server's is the one it had when it started
            self._pool = ProcessPoolExecutor(workers, mp_context=start_fork_server(), initializer=_worker_setup,
                                             initargs=(dict(os.environ),))
            # the pool's first call waits for the fork server's imports: calls are handed to the pool by
            # a thread of their own, so that `submit` never waits
            self._sender = ThreadPoolExecutor(1, thread_name_prefix="slipdiff-submit")

    def map(self, fn, jobs: list):
        return self._pool.map(fn, jobs) if self._pool is not None else map(fn, jobs)

    def submit(self, fn, *args) -> Future:
        if self._pool is None:
            return run_now(fn, *args)
        out = Future()
        self._sender.submit(self._send, out, fn, args)
        return out

    def _send(self, out: Future, fn, args: tuple) -> None:
        # the result comes back as plain pickled bytes: torch sends tensors between processes through
        # shared memory otherwise, which the worker may reuse before the driver reads them
        try:
            sent = self._pool.submit(_pickled, fn, *args)
        except BaseException as exc:  # a pool that broke or was shut down
            out.set_exception(exc)
            return
        sent.add_done_callback(lambda f: out.set_exception(f.exception()) if f.exception() else
                               out.set_result(pickle.loads(f.result())))

    def run_here(self, fn, *args) -> Future:
        """`fn(*args)` run in the driver now, as a worker would run it (with workers: torch on one thread)."""
        return run_now(fn, *args) if self._pool is None else run_now(_on_one_thread, fn, *args)

    def shutdown(self) -> None:
        if self._pool is not None:
            self._sender.shutdown()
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
        if address is None:
            try:
                ray.init(num_cpus=workers, **options)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise SlipdiffError(f"cannot start a local Ray cluster: {str(exc).splitlines()[0]}") from None
        else:
            # Ray retries its cluster's GCS about once a second, 20 times, and its C++ client logs a
            # warning each time: the retries bounded by CONNECT_TIMEOUT (for this join only: a local
            # cluster's start reads the same variable), the log kept for a join that works
            with _environment(RAY_gcs_server_port_wait_time_s=str(int(CONNECT_TIMEOUT))), _stderr_held() as held:
                try:
                    ray.init(address=address, **options)
                except (ConnectionError, RuntimeError, ValueError) as exc:
                    held.drop()
                    why = held.last_line_after(_GCS_REFUSAL) or f"no Ray cluster answered within {CONNECT_TIMEOUT:g} s"
                    raise SlipdiffError(f"cannot join the Ray cluster at {address}: {str(exc).splitlines()[0]} ({why})"
                                        + (_TOKEN_HINT if "Authentication token" in why else "")) from None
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

    def run_here(self, fn, *args) -> Future:
        """`fn(*args)` run in the driver now, as a Ray worker would run it (torch on one thread)."""
        return run_now(_on_one_thread, fn, *args)

    def shutdown(self) -> None:
        self._ray.shutdown()


def start_fork_server():
    """The local workers' multiprocessing context, its fork server started now: it imports
    WORKER_PRELOAD (about 8 core-seconds) while the caller goes on (the CLI calls this before its own
    imports of the same modules). Where there is no fork server (Windows), spawned workers, each
    importing what it needs."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    from multiprocessing import forkserver

    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(WORKER_PRELOAD))
    forkserver.ensure_running()
    return context


def _on_one_thread(fn, *args):
    """`fn(*args)` with torch on one thread, as the workers run it (`_worker_setup`): the same numbers
    (a reduction split over other threads may round otherwise)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(threads)


def _worker_setup(environment: dict) -> None:
    """A local worker's torch runs its ops in one thread, as Ray's workers do (OMP_NUM_THREADS=1): the
    workers are the parallelism, and torch's own threads beside them oversubscribe the cores (two
    objects prepared at once, each deformation on as many threads as there are cores). The worker
    runs WORKER_NICENESS below the driver, with the driver's `environment` (SLIPDIFF_CACHE and the
    like, as they were when the backend was made)."""
    import torch

    os.environ.clear()
    os.environ.update(environment)

    torch.set_num_threads(1)
    os.nice(WORKER_NICENESS)


def _pickled(fn, *args) -> bytes:
    return pickle.dumps(fn(*args))


def run_now(fn, *args) -> Future:
    """`fn(*args)` run here and now, as a finished future."""
    done = Future()
    done.set_result(fn(*args))
    return done


@contextlib.contextmanager
def _environment(**values: str):
    """Environment variables set inside the block (where not set already) and as they were after it."""
    added = {k: v for k, v in values.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


class _stderr_held(contextlib.AbstractContextManager):
    """What the process (its C++ libraries included) writes to file descriptor 2 inside the block is
    held back and written out at the end, unless `drop()` was called (a failure that says it in one line)."""

    def __enter__(self):
        sys.stderr.flush()
        self._saved, self._file, self._keep = os.dup(2), tempfile.TemporaryFile(), True
        os.dup2(self._file.fileno(), 2)
        return self

    def drop(self) -> None:
        self._keep = False

    def last_line_after(self, marker: str) -> str | None:
        """What follows `marker` on the last line held back that has it."""
        self._file.seek(0)
        lines = [line for line in self._file.read().decode(errors="replace").splitlines() if marker in line]
        return lines[-1].split(marker, 1)[1].strip() if lines else None

    def __exit__(self, *exc):
        sys.stderr.flush()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        if self._keep:
            self._file.seek(0)
            sys.stderr.write(self._file.read().decode(errors="replace"))
        self._file.close()
        return False


# what an HTTP/2 client sends first (the preface and an empty SETTINGS frame): a Ray cluster's GCS is a
# gRPC server, which answers with a SETTINGS frame of its own (type 4 in the frame header's fourth byte)
_HTTP2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def _reachable(address: str) -> None:
    """A one-line error, within CONNECT_TIMEOUT, when nothing listens at HOST:PORT or what listens there
    is no gRPC server (Ray's own connect would retry it for minutes). A cluster with TLS
    (RAY_USE_TLS) answers in TLS, so there only the connection is checked."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SlipdiffError(f"--address must be HOST:PORT or auto, got {address!r}")
    try:
        connection = socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT)
    except OSError as exc:
        raise SlipdiffError(f"cannot reach the Ray cluster at {address} within {CONNECT_TIMEOUT:g} s ({exc}); "
                            "start it with `ray start --head` or check the address") from None
    with connection:
        if os.environ.get("RAY_USE_TLS", "0").lower() not in ("0", "false", ""):
            return
        answer = b""
        try:
            connection.sendall(_HTTP2_HELLO)
            while len(answer) < 9 and (part := connection.recv(9 - len(answer))):
                answer += part
        except TimeoutError:
            raise SlipdiffError(f"cannot join the Ray cluster at {address}: something accepts connections there but does "
                                f"not answer within {CONNECT_TIMEOUT:g} s, so it is no Ray cluster; check the address") from None
        except OSError:
            pass  # it hung up: no gRPC server either
    if len(answer) < 9 or answer[3] != 4:
        raise SlipdiffError(f"cannot join the Ray cluster at {address}: what listens there is no gRPC server "
                            "(a Ray cluster's address is its head's GCS port, 6379 by default); check the address")


def open_backend(name: str, workers: int, address: str | None = None):
    """The backend `name` (BACKENDS) with `workers` workers (a joined Ray cluster: all of its CPUs)."""
    if name not in BACKENDS:
        raise SlipdiffError(f"unknown --backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if address is not None and name != "ray":
        raise SlipdiffError("--address is for --backend ray")
    return RayBackend(workers, address) if name == "ray" else LocalBackend(workers)
