"""Several `vf serve` processes behind one address (`--reuse-port`): the kernel spreads the
sessions over them, each session stays with its process, and when one process stops the others
go on taking new sessions. Real processes, a real export (random weights, the tiny shapes)."""

import os
import signal
import subprocess
import time
from collections import Counter

import numpy as np
import pytest

pytest.importorskip("torch")
# Several server processes, one per core: run with the other core free.
pytestmark = [pytest.mark.torch, pytest.mark.slow, pytest.mark.serial]

from toy import free_port  # noqa: E402

from experiments.stress_serve import CAMERA, IMAGE, STATE_DIM, write_random_export  # noqa: E402
from vfjax.client import CriticClient, health  # noqa: E402


def _tick(client: CriticClient, k: int) -> dict:
    image = np.full((*IMAGE, 3), 40 * k % 256, np.uint8)
    return client.infer({CAMERA: image}, np.zeros(STATE_DIM, np.float32), 0.5 * k)


def test_sessions_spread_over_processes_that_share_one_port(tmp_path, vf_exe):
    export = write_random_export(tmp_path / "export")
    port = free_port()
    uri = f"ws://127.0.0.1:{port}"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [vf_exe, "serve", str(export), "--host", "127.0.0.1", "--port", str(port), "--reuse-port"]
    logs = [open(tmp_path / f"serve-{i}.log", "w") for i in range(2)]
    procs = [subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env) for f in logs]
    try:
        deadline = time.monotonic() + 300
        pids: Counter = Counter()
        while len(pids) < 2 and time.monotonic() < deadline:  # until both have taken sessions
            assert all(p.poll() is None for p in procs), (tmp_path / "serve-0.log").read_text()
            if health(uri):
                with CriticClient(uri) as c:
                    pids[c.metadata["worker_pid"]] += 1
            else:
                time.sleep(0.2)
        assert set(pids) == {p.pid for p in procs}, pids

        # 16 sessions at once: spread over both, each answered by the process that took it
        clients = [CriticClient(uri) for _ in range(16)]
        try:
            where = Counter(c.metadata["worker_pid"] for c in clients)
            for k in range(3):
                for c in clients:
                    reply = _tick(c, k)
                    assert reply["type"] == "value" and reply["tick"] == k, reply
        finally:
            for c in clients:
                c.close()
        assert set(where) <= {p.pid for p in procs} and sum(where.values()) == 16

        # one process stops (as a restart would): new sessions all go to the other
        procs[0].send_signal(signal.SIGINT)
        procs[0].wait(timeout=60)
        for _ in range(6):
            with CriticClient(uri) as c:
                assert c.metadata["worker_pid"] == procs[1].pid
                assert _tick(c, 0)["type"] == "value"
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs:
            f.close()
