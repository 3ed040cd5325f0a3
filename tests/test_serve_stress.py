"""The live critic under load and fuzz (experiments/stress_serve.py; docs/reliability.md).

A real `vf serve` process on loopback with an export of random weights, K well-formed sessions at
2 Hz in their own process, hypothesis-driven fuzzing connections (each its own process), a
reconnect storm and a client that never reads, all at once. The short form (`make test`) runs
about 15 s of it; the long forms (`make test-long`) ten minutes and an hour, with the memory
check.
"""

import pytest

pytest.importorskip("torch")
# Its deadlines (2 Hz sessions answered on time under load) need the other core free.
pytestmark = [pytest.mark.torch, pytest.mark.serial]

from experiments import stress_serve as S  # noqa: E402

# What the issue names, each of which the fuzzers and the storm must have sent at least once.
KINDS = (
    "garbage bytes",  # malformed msgpack
    "random msgpack object",
    "random request map",  # wrong types
    "array header: too few bytes",
    "image: float32",  # wrong dtypes and shapes
    "image: 2-D",
    "state: short",
    "state: NaN",
    "timestamp: NaN",
    "empty message",
    "oversized",
    "huge message (closed)",
    "nesting bomb",
    "length bomb",
    "timestamp: backwards",  # out of order
    "timestamp: duplicate",
    "abrupt disconnect mid-frame",
    "storm: dropped mid-frame",  # reconnect storm on other connections
    "storm: never sent, dropped",
    "slow reader: sent, never read",
    "good tick",
)
LIMIT_MB = 0.25


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return S.write_random_export(tmp_path_factory.mktemp("stress") / "export")


def run_stress(export, tmp_path, **kwargs):
    limit = int(LIMIT_MB * (1 << 20))
    args = ("--max-message-mb", str(LIMIT_MB), "--max-sessions", "16")
    with S.serve_process(export, *args, log=tmp_path / "serve.log") as (uri, proc):
        report = S.stress(uri, proc.pid, limit=limit, **kwargs)
        alive = proc.poll() is None
    S.print_report(report)
    assert alive, (tmp_path / "serve.log").read_text()[-3000:]
    return report


def check_common(r):
    assert r["problems"] == [], "\n".join(r["problems"])
    assert r["server_alive"] and r["sessions_left"] == 0
    missing = [k for k in KINDS if r["fuzz"].get(k, 0) == 0]
    assert not missing, f"the fuzzers never sent: {missing}"
    assert r["fuzz"]["hypothesis connections"] > 0  # hypothesis's own draws ran, not only the sweep
    # Every well-formed tick answered with its value (none refused, none unanswered).
    t = r["ticks"]
    assert t["refused"] == 0 and t["served"] + t["late"] == r["sessions"] * 2 * r["duration_s"]


@pytest.mark.slow
def test_sessions_at_2hz_are_answered_while_fuzzers_and_a_storm_hit_the_server(export, tmp_path):
    r = run_stress(export, tmp_path, sessions=2, duration_s=15, fuzzers=1, storm_hz=2, seed=0)
    check_common(r)
    # Every tick answered, none after more than 5 s (a hung or starved session). Whether each
    # came within its 500 ms depends on the machine's tick (4x slower CI machines exist); the
    # long form asserts it, and docs/reliability.md states it per K.
    assert r["round_trip_ms"]["max"] < 5000, r["round_trip_ms"]


@pytest.mark.slow
@pytest.mark.long  # ten minutes: `make test-long`
def test_ten_minutes_of_load_and_fuzz_leave_memory_flat_and_every_tick_on_time(export, tmp_path):
    r = run_stress(export, tmp_path, sessions=2, duration_s=600, fuzzers=2, storm_hz=5, seed=1)
    check_common(r)
    assert r["ticks"]["late"] == 0, r["ticks"]
    # Memory nearly flat (docs/reliability.md: +15 MiB in ten minutes, 0.91 MiB/min over the
    # second half): under 2 MiB a minute over the second half, under 32 MiB in all.
    m = r["memory"]
    assert m["slope_mb_per_min_2nd_half"] < 2.0 and m["end_mb"] - m["start_mb"] < 32, m
    # The reader that never reads was dropped by the server (its keepalive), not kept.
    assert r["fuzz"]["slow reader: dropped by the server"] > 0


@pytest.mark.slow
@pytest.mark.long  # one hour: `make test-long`
def test_an_hour_of_load_and_fuzz_levels_memory_off_and_keeps_every_tick_on_time(export, tmp_path):
    """The soak: the ten-minute run's load for an hour. Does the server's memory level off,
    or keep the ten minutes' 0.91 MiB a minute (55 MiB an hour)? Asserted before the first
    hour-long run: over the second half under 1 MiB a minute, every tick on time, no session
    left (docs/reliability.md has the run's figures)."""
    r = run_stress(export, tmp_path, sessions=2, duration_s=3600, fuzzers=2, storm_hz=5, seed=2)
    check_common(r)
    assert r["ticks"]["late"] == 0, r["ticks"]
    m = r["memory"]
    assert m["slope_mb_per_min_2nd_half"] < 1.0, m
    assert r["fuzz"]["slow reader: dropped by the server"] > 0
