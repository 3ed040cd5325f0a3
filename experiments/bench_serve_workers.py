"""K live sessions at 2 Hz against the number of `vf serve` processes behind one address.

N processes of `vf serve EXPORT --reuse-port` listen on the same port (the kernel's SO_REUSEPORT
hands each new connection to one of them, and a session stays with the process that accepted
it), each with `--threads` torch threads; K well-formed sessions (the stress harness's load:
every reply checked, a tick late when its reply comes after the next tick is due) tick at
`--rate-hz` for `--duration-s`. Prints served / late / refused and the median and 95th
percentile round trip for each (N, K), and how the sessions spread over the processes.

    python experiments/bench_serve_workers.py --workers 1,2 --sessions 4,8,16

The export is the stress harness's (the paper's architecture at the tiny config, random weights,
a random-initialised ViT-S/16 at 32 px) unless --export; docs/benchmarks.md has the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from experiments.stress_serve import free_port, load_sessions, serve_process, write_random_export
from vfjax.client import CriticClient, health


@contextlib.contextmanager
def servers(export: Path, n: int, threads: int, logs: Path):
    """N `vf serve --reuse-port` processes on one free loopback port (the stress harness's
    `serve_process` each, its log `LOGS/serve-N-I.log`); yields the uri."""
    port = free_port()
    with contextlib.ExitStack() as stack:
        for i in range(n):
            # each listens before the next starts: a connection never meets a half-started one
            uri, _ = stack.enter_context(
                serve_process(
                    export, "--reuse-port", log=logs / f"serve-{n}-{i}.log", threads=threads,
                    port=port, ready=lambda proc: _listening(proc.pid),
                )
            )  # fmt: skip
        assert health(uri)
        yield uri


def _listening(pid: int) -> bool:
    """Whether process `pid` holds a listening TCP socket (from /proc, no psutil)."""
    try:
        inodes = {
            os.readlink(f"/proc/{pid}/fd/{fd}")[8:-1]
            for fd in os.listdir(f"/proc/{pid}/fd")
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:[")
        }
    except OSError:
        return False
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                    return True
    return False


def spread(uri: str, k: int) -> Counter:
    """Which process (its pid, from the session's metadata) each of k connections reached."""
    clients = [CriticClient(uri) for _ in range(k)]
    try:
        return Counter(c.metadata.get("worker_pid") for c in clients)
    finally:
        for c in clients:
            c.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--export", type=Path)
    ap.add_argument("--workers", default="1,2", help="server process counts, comma-separated")
    ap.add_argument("--sessions", default="4,8,16", help="K, comma-separated")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads per server process (0: torch's default)",
    )
    ap.add_argument("--rate-hz", type=float, default=2.0)
    ap.add_argument("--duration-s", type=float, default=20.0)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_serve_workers-") as tmp:
        tmp = Path(tmp)
        export = args.export or write_random_export(tmp / "export")
        print(f"{os.cpu_count()} CPUs; {args.threads} torch thread(s) per server process; "
              f"{args.rate_hz:g} Hz for {args.duration_s:g} s")  # fmt: skip
        print(
            "| processes | K | ticks | served | late | refused | round trip p50 / p95 ms | spread |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for n in [int(x) for x in args.workers.split(",")]:
            with servers(export, n, args.threads, tmp) as uri:
                for k in [int(x) for x in args.sessions.split(",")]:
                    where = spread(uri, k)
                    r = load_sessions(uri, k, args.rate_hz, args.duration_s, episode_ticks=40)
                    rtt = np.asarray(r["rtt_ms"]) if r["rtt_ms"] else np.asarray([np.nan])
                    total = r["served"] + r["late"] + r["refused"]
                    print(
                        f"| {n} | {k} | {total} | {r['served']} | {r['late']} | {r['refused']} "
                        f"| {np.percentile(rtt, 50):.0f} / {np.percentile(rtt, 95):.0f} "
                        f"| {sorted(where.values(), reverse=True)} |",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
