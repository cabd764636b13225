"""The main job on a Ray cluster: the same episodes as the local backend, and clear errors."""

import http.server
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from slipdiff.backends import open_backend
from slipdiff.cli import main
from slipdiff.errors import SlipdiffError
from slipdiff.lerobot_io import IMAGE_KEY, open_dataset
from slipdiff.packed import read_arrays, work_file
from slipdiff.pipeline import Source, generate

EXE = str(Path(sys.executable).with_name("slipdiff"))


def test_ray_and_local_give_the_same_variants_verdicts_and_episodes(tmp_path):
    runs = {b: generate([Source("hex_nut")], tmp_path / b, variants=3, workers=2, image_size=32, backend=b,
                        progress=False) for b in ("local", "ray")}
    assert runs["ray"]["backend"] == {"name": "ray", "workers": 2, "device": "cpu"} and runs["local"]["backend"]["name"] == "local"
    assert runs["ray"]["objects"] == runs["local"]["objects"] and runs["ray"]["episodes"] >= 2
    for k in range(3):
        with read_arrays(work_file(tmp_path / "local", "hex_nut", k)) as a, \
                read_arrays(work_file(tmp_path / "ray", "hex_nut", k)) as b:
            assert json.loads(str(a["record"])) == json.loads(str(b["record"]))
            assert set(a.files) == set(b.files)
            for key in ("state", "action", "object_pose", "images_front"):
                if key in a.files:
                    assert np.array_equal(a[key], b[key]), key
    ds = open_dataset(tmp_path / "ray" / "dataset")
    assert ds.meta.features[IMAGE_KEY]["dtype"] == "video" and ds.num_episodes == runs["ray"]["episodes"]
    assert "ray backend, 2 workers" in (tmp_path / "ray" / "report" / "index.html").read_text()


def test_an_address_where_no_cluster_listens_is_a_one_line_error_in_seconds():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.perf_counter()
    with pytest.raises(SlipdiffError, match=f"cannot reach the Ray cluster at 127.0.0.1:{port}"):
        open_backend("ray", 1, f"127.0.0.1:{port}")
    assert time.perf_counter() - t < 15
    with pytest.raises(SlipdiffError, match="HOST:PORT"):
        open_backend("ray", 1, "nowhere")
    with pytest.raises(SlipdiffError, match="--address is for --backend ray"):
        open_backend("local", 1, "auto")


class _QuietHandler(http.server.BaseHTTPRequestHandler):
    def log_message(self, *args):  # the server's own log would land on the test's stderr
        pass


def test_an_address_that_accepts_but_is_no_ray_cluster_is_a_one_line_error_in_seconds(capfd):
    """Something there accepts connections but is no Ray cluster: silent to a gRPC client's hello, or an
    HTTP/1 server. Either is a one-line error within CONNECT_TIMEOUT (Ray's own connect retries each
    for minutes, 41 s an attempt, logging a warning every time)."""
    with socket.socket() as silent:  # accepts connections (the kernel's backlog) and never speaks
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        port = silent.getsockname()[1]
        t = time.perf_counter()
        with pytest.raises(SlipdiffError, match=f"at 127.0.0.1:{port}: something accepts connections there but does not answer"):
            open_backend("ray", 1, f"127.0.0.1:{port}")
        assert time.perf_counter() - t < 15
    server = http.server.HTTPServer(("127.0.0.1", 0), _QuietHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    t = time.perf_counter()
    try:
        with pytest.raises(SlipdiffError, match=f"at 127.0.0.1:{port}: what listens there is no gRPC server"):
            open_backend("ray", 1, f"127.0.0.1:{port}")
    finally:
        server.shutdown()
    assert time.perf_counter() - t < 15
    assert capfd.readouterr().err == ""


def test_local_workers_run_below_the_driver_on_one_torch_thread_with_the_tasks_modules_loaded():
    from slipdiff.backends import WORKER_NICENESS, WORKER_PRELOAD, LocalBackend

    backend = LocalBackend(2)
    try:
        assert list(backend.map(os.nice, [0, 0])) == [os.nice(0) + WORKER_NICENESS] * 2
        assert list(backend.map(_torch_threads, [None])) == [1]
        # a task that imports nothing finds what the fork server imported once for all workers
        loaded = f"[name in __import__('sys').modules for name in {WORKER_PRELOAD!r}]"
        assert backend.submit(eval, loaded).result() == [True] * len(WORKER_PRELOAD)
    finally:
        backend.shutdown()


def test_local_workers_see_the_drivers_environment_as_it_is_when_the_backend_is_made(monkeypatch):
    """The fork server keeps the environment it started with; each backend's workers get the driver's."""
    from slipdiff.backends import LocalBackend

    read = "__import__('os').environ.get('SLIPDIFF_TEST_MARK')"
    first = LocalBackend(2)
    try:
        assert first.submit(eval, read).result() is None  # the fork server runs from here on
    finally:
        first.shutdown()
    monkeypatch.setenv("SLIPDIFF_TEST_MARK", "set later")
    second = LocalBackend(2)
    try:
        assert second.submit(eval, read).result() == "set later"
    finally:
        second.shutdown()



_GATED_SUBMIT = """
import os, sys
from slipdiff import backends
backends.WORKER_PRELOAD = ("gate",) + backends.WORKER_PRELOAD
backend = backends.LocalBackend(2)
pid = backend.submit(os.getpid)
print("returned", pid.done(), flush=True)
open(sys.argv[1], "w").close()  # the fork server's imports go on
print("ran in a worker", pid.result() != os.getpid(), flush=True)
backend.shutdown()
"""
_GATE = """
import os, time
deadline = time.monotonic() + 30
while not os.path.exists(os.environ["GATE"]) and time.monotonic() < deadline:
    time.sleep(0.05)
if not os.path.exists(os.environ["GATE"]):
    open(os.environ["GATE"] + ".timed-out", "w").close()
"""


def test_a_call_submitted_while_the_fork_server_still_imports_returns_at_once_and_runs_in_a_worker(tmp_path):
    """The fork server imports WORKER_PRELOAD for seconds (here: until a gate file appears, which the
    driver writes only once `submit` has returned), so that the driver can work meanwhile."""
    (tmp_path / "gate.py").write_text(_GATE)
    gate = tmp_path / "open"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]), "GATE": str(gate)}
    proc = subprocess.run([sys.executable, "-c", _GATED_SUBMIT, str(gate)], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["returned False", "ran in a worker True"]
    assert not (tmp_path / "open.timed-out").exists()  # the fork server did wait for the gate


def test_work_run_here_runs_as_a_worker_would_and_the_drivers_torch_keeps_its_threads():
    import torch

    from slipdiff.backends import LocalBackend

    threads = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        alone = LocalBackend(1)  # the driver does all the work: all of its threads
        assert alone.run_here(_torch_threads, None).result() == 3
        backend = LocalBackend(2)
        try:
            assert backend.run_here(_torch_threads, None).result() == 1 == backend.submit(_torch_threads, None).result()
        finally:
            backend.shutdown()
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(threads)


def test_the_driver_prepares_the_first_object_while_the_workers_prepare_the_next_each_object_once(tmp_path, monkeypatch):
    from slipdiff import backends, pipeline

    calls = []
    for way, method in (("worker", "submit"), ("driver", "run_here")):
        original = getattr(backends.LocalBackend, method)

        def recorded(self, fn, *args, _way=way, _original=original):
            if fn is pipeline.prepare_object:
                calls.append((_way, args[0].name))
            return _original(self, fn, *args)

        monkeypatch.setattr(backends.LocalBackend, method, recorded)
    names = ["hex_nut", "hex_screw", "l_bracket", "spur_gear"]
    summary = generate([Source(n) for n in names], tmp_path / "run", variants=1, workers=2, image_size=0, progress=False)
    assert list(summary["objects"]) == names
    assert calls[:3] == [("worker", names[1]), ("worker", names[2]), ("driver", names[0])]
    assert sorted(name for _, name in calls) == sorted(names)  # each once


def _torch_threads(_) -> int:
    import torch

    return torch.get_num_threads()


def test_an_unknown_backend_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([EXE, "generate", "--objects", "hex_nut", "--backend", "spark", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "spark" in proc.stderr
    assert main(["generate", "--objects", "hex_nut", "--address", "auto", "--out", str(tmp_path / "p")]) == 2
