"""lerobot's video encoder (SVT-AV1) run as root makes threads real-time; the guard keeps them
normal (features/scheduling.py says why that matters)."""

import os
import subprocess
import sys
import textwrap

import pytest

root_only = pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0,
    reason="SVT-AV1 asks for a real-time policy only when it runs as root",
)

# Encode 12 frames with libsvtav1 through PyAV (what lerobot's encoder calls), with or without
# the guard; print the policies of every thread while the encoder is open, the calling thread's
# afterwards and that of a thread started afterwards, and the file's bytes' digest.
ENCODE = textwrap.dedent(
    """
    import contextlib, glob, hashlib, json, os, sys, tempfile, threading
    import av, numpy as np
    from features.scheduling import normal_scheduling

    def policies():
        out = []
        for task in glob.glob("/proc/self/task/*"):
            with contextlib.suppress(OSError):
                out.append(os.sched_getscheduler(int(task.rsplit("/", 1)[1])))
        return out

    guard = normal_scheduling() if sys.argv[1] == "guarded" else contextlib.nullcontext()
    path = os.path.join(tempfile.mkdtemp(), "v.mp4")
    with guard:
        container = av.open(path, "w")
        stream = container.add_stream("libsvtav1", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        rng = np.random.default_rng(0)
        during = None
        for i in range(12):
            image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
            if i == 0:
                during = policies()
        for packet in stream.encode():
            container.mux(packet)
        container.close()
    later = []
    t = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0)))
    t.start(); t.join()
    print(json.dumps({
        "during": during, "caller": os.sched_getscheduler(0), "later": later[0],
        "sha256": hashlib.sha256(open(path, "rb").read()).hexdigest(),
    }))
    """
)


def encode(mode: str) -> dict:
    import json

    out = subprocess.run(
        [sys.executable, "-c", ENCODE, mode], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@root_only
def test_svt_av1_as_root_makes_threads_real_time_and_the_guard_keeps_them_normal():
    bare, guarded = encode("bare"), encode("guarded")
    # The cause: the encoder's threads and the caller are under SCHED_FIFO, and so is every
    # thread the caller starts afterwards.
    assert bare["during"].count(os.SCHED_FIFO) > 1, bare
    assert bare["caller"] == os.SCHED_FIFO and bare["later"] == os.SCHED_FIFO, bare
    # Guarded: no thread of the process is real-time, during or after, and the video is the same.
    assert set(guarded["during"]) == {os.SCHED_OTHER}, guarded
    assert guarded["caller"] == os.SCHED_OTHER and guarded["later"] == os.SCHED_OTHER
    assert guarded["sha256"] == bare["sha256"]


def test_the_guard_puts_back_a_policy_changed_inside_it_and_the_capability_after_it():
    from features.scheduling import _SYSCALLS, CAP_SYS_NICE, normal_scheduling

    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with normal_scheduling():
        # What the encoder does to its caller (allowed to anyone: a batch policy, no privilege)
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    import platform

    if os.geteuid() == 0 and platform.machine() in _SYSCALLS:
        status = open("/proc/thread-self/status").read()
        effective = int(
            next(x for x in status.splitlines() if x.startswith("CapEff")).split()[1], 16
        )
        assert effective & (1 << CAP_SYS_NICE), "CAP_SYS_NICE was not given back"
