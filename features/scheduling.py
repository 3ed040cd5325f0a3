"""Keep a process's threads under the normal scheduling policy while lerobot encodes video.

The cause, measured (tests/test_scheduling.py): the SVT-AV1 encoder (`libsvtav1`, lerobot's
default codec; the libSvtAv1Enc 3.0.0 that PyAV 15.1 bundles), when its process runs as root,
puts every thread it starts under the real-time policy SCHED_FIFO at priority 99, and with them
the thread that opened the encoder, which keeps the policy after the encoder is closed. A thread
started later inherits its creator's policy: after `vf filter` or `vf sim` wrote their videos,
the next threads (a server's critic, JAX's and torch's pools) would be real-time too, and two of
them spinning on a two-core machine starve everything else, the kernel's own work included. In
a container, where most users run as root, this is the common case.

`normal_scheduling()` around the code that encodes: on Linux, as root, it takes CAP_SYS_NICE out
of the calling thread's effective capabilities for the duration (threads inherit a thread's
capabilities, so the encoder's threads cannot take a real-time policy either: SVT-AV1 says once
"Failed to set thread priority" and encodes the same bytes), then gives it back; and whatever
happened, it puts the calling thread's own policy back as it found it. Elsewhere (not root, not
Linux, an architecture whose system-call numbers are not below) only the second half runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import platform
from collections.abc import Iterator

CAP_SYS_NICE = 23
_LINUX_CAPABILITY_VERSION_3 = 0x20080522
# capget, capset: glibc exports no wrapper, so they are called by number
_SYSCALLS = {"x86_64": (125, 126), "aarch64": (90, 91)}


class _Header(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _Data(ctypes.Structure):
    _fields_ = [
        ("effective", ctypes.c_uint32),
        ("permitted", ctypes.c_uint32),
        ("inheritable", ctypes.c_uint32),
    ]


def _capabilities(libc, number: int, data=None):
    """The calling thread's capabilities (capget), or set them to `data` (capset)."""
    header = _Header(_LINUX_CAPABILITY_VERSION_3, 0)
    data = data if data is not None else (_Data * 2)()
    if libc.syscall(number, ctypes.byref(header), data) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    return data


def _drop_sys_nice():
    """Take CAP_SYS_NICE out of the calling thread's effective set; returns what puts it back,
    or None where nothing was taken (not root, not Linux, not allowed)."""
    numbers = _SYSCALLS.get(platform.machine())
    if numbers is None or not hasattr(os, "geteuid") or os.geteuid() != 0:
        return None
    capget, capset = numbers
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        data = _capabilities(libc, capget)
        if not data[0].effective & (1 << CAP_SYS_NICE):
            return None
        before = data[0].effective
        data[0].effective = before & ~(1 << CAP_SYS_NICE)
        _capabilities(libc, capset, data)
    except (OSError, AttributeError):
        return None

    def restore() -> None:
        with contextlib.suppress(OSError):
            now = _capabilities(libc, capget)
            now[0].effective = before
            _capabilities(libc, capset, now)

    return restore


@contextlib.contextmanager
def normal_scheduling() -> Iterator[None]:
    """Run the block (lerobot writing or re-encoding videos) without real-time threads: see the
    module's docstring."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):  # no scheduling API here: nothing to keep
        yield
        return
    restore = _drop_sys_nice()
    try:
        yield
    finally:
        if restore is not None:
            restore()
        with contextlib.suppress(OSError):
            now = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
            if now != (policy, param.sched_priority):
                os.sched_setscheduler(0, policy, param)
