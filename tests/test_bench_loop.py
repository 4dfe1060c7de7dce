"""`vfd bench loop`: JSON shape and internal consistency of a tiny run (no timing asserts)."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from vfd_hal.bench import loop
from vfd_hal.cli.main import main
from vfd_hal.errors import InputError

SAMPLES = 500
JUMP_EVERY = 200


@pytest.fixture(scope="module")
def doc() -> dict:
    """One short run through the CLI: 0.2 s loops, 500 samples per latency measurement."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["bench", "loop", "--quick", "--seconds", "0.2", "--samples", str(SAMPLES),
                   "--jump-every", str(JUMP_EVERY), "--seed", "3"])
    assert rc == 0
    return json.loads(buf.getvalue())


def _ordered(d: dict, prefix: str = "") -> None:
    assert 0.0 <= d[f"{prefix}p50_us"] <= d[f"{prefix}p99_us"] <= d[f"{prefix}max_us"]


@pytest.mark.parametrize("variant, spin_us", [("sleep", 0.0), ("sleep_spin", 200.0)])
def test_loop_counts_are_consistent(doc: dict, variant: str, spin_us: float) -> None:
    r = doc["loop_1khz"][variant]
    assert r["spin_us"] == spin_us
    assert r["deadlines"] == 201  # 0.2 s at 1 kHz, both ends included
    # every deadline of the run was either served by a cycle or skipped after an overrun
    assert r["cycles"] + r["skipped_deadlines"] == r["deadlines"]
    # a cycle that started after its next deadline also ended after it, and skipped one
    assert r["missed_deadlines"] <= r["overruns"]
    assert r["missed_deadlines"] <= r["skipped_deadlines"]
    assert r["meets_budget"] == (r["missed_deadlines"] == 0)
    _ordered(r, "lateness_")
    assert 0.0 < r["exec_p50_us"] <= r["exec_p99_us"]


def test_the_bare_python_loop_is_measured_in_the_same_run(doc: dict) -> None:
    loops = doc["loop_1khz"]
    bare = loops["bare_python_loop"]
    assert bare["deadlines"] == 201 and bare["cycles"] <= bare["deadlines"]
    _ordered(bare, "lateness_")
    for v in ("sleep", "sleep_spin"):  # the DESIGN criterion, judged in this very run
        assert loops["no_worse_than_bare_loop"][v] == (
            loops[v]["missed_deadlines"] <= bare["missed_deadlines"])


@pytest.mark.parametrize("mode", ["one_process", "two_processes"])
def test_latency_counts_and_ratios(doc: dict, mode: str) -> None:
    lat = doc["latency"]
    assert lat["samples"] == SAMPLES and lat["jump_every"] == JUMP_EVERY
    r = lat[mode]
    base, glr, ev = r["baseline"], r["sample_to_glr"], r["sample_to_event"]
    for part in (base, glr):
        assert part["sent"] == SAMPLES
        assert part["received"] + part["lost"] == part["sent"]
        _ordered(part)
    assert base["lost"] == 0  # the bare echo's publisher blocks on congestion: nothing dropped
    # the cell's wall-clock streams drop on congestion (a stalled peer must not freeze the
    # sensor loop): how many go is a figure of the machine's load, reported above; the
    # detection events block (transport.MUST_ARRIVE), so each injected step gives its event
    # steps at 200 and 400: each 6 N step (3× the detectable size) gives one event
    assert ev["jumps_injected"] == 2
    assert ev["events"] == 2
    _ordered(ev)
    for name, part in (("sample_to_glr", glr), ("sample_to_event", ev)):
        for q in ("p50", "p99"):
            want = part[f"{q}_us"] / base[f"{q}_us"]
            assert r["ratio_to_baseline"][name][q] == pytest.approx(want, abs=1e-3)
    # the echo's events: one per jump interval, each delivered, compared with the events
    be = base["event"]
    assert be["every"] == JUMP_EVERY and be["sent"] == ev["jumps_injected"] == be["received"]
    assert be["payload_bytes"] > base["payload_bytes"]  # an encoded DetectionEvent is larger
    _ordered(be)
    same = r["ratio_to_same_rate_echo"]
    assert same["sample_to_glr"] == r["ratio_to_baseline"]["sample_to_glr"]
    for q in ("p50", "p99"):
        assert same["sample_to_event"][q] == pytest.approx(ev[f"{q}_us"] / be[f"{q}_us"],
                                                           abs=1e-3)


def test_one_process_budget_flag_and_two_process_endpoint(doc: dict) -> None:
    one = doc["latency"]["one_process"]
    assert one["budget_event_p99_ratio"] == 1.5
    assert one["meets_budget"] == (one["ratio_to_baseline"]["sample_to_event"]["p99"] <= 1.5)
    assert doc["latency"]["two_processes"]["endpoint"].startswith("tcp/127.0.0.1:")
    assert doc["machine"]["cpus"] >= 1


def test_signal_has_steps_of_the_given_size_every_n_samples() -> None:
    s = loop.Signal.make(1000, 250, 6.0, seed=1)
    assert s.jumps == 3  # at 250, 500, 750
    blocks = s.forces.reshape(4, 250).mean(axis=1)
    np.testing.assert_allclose(blocks, [10.0, 16.0, 10.0, 16.0], atol=0.05)
    np.testing.assert_array_equal(s.forces, loop.Signal.make(1000, 250, 6.0, seed=1).forces)


def test_signal_rejects_steps_closer_than_twice_the_window() -> None:
    with pytest.raises(InputError, match="--jump-every must be >= 200"):
        loop.Signal.make(1000, 150, 6.0, seed=0)
    with pytest.raises(InputError, match="--samples must be >= 1"):
        loop.Signal.make(0, 250, 6.0, seed=0)


@pytest.mark.parametrize("argv, match", [
    (["--seconds", "0"], "--seconds must be > 0"),
    (["--spin-us", "-1"], "--spin-us must be >= 0"),
    (["--jump-n", "0"], "--jump-n must be a positive force"),
    (["--samples", "0"], "--samples must be >= 1"),
])
def test_bad_arguments_exit_2_before_measuring(argv: list[str], match: str,
                                               capsys: pytest.CaptureFixture) -> None:
    assert main(["bench", "loop", *argv]) == 2
    captured = capsys.readouterr()
    assert match in captured.err
    assert captured.out == ""  # nothing was measured


def test_latencies_record_ignores_warmup_and_duplicates() -> None:
    rec = loop.Latencies(3)
    rec.record(-5, 0)
    assert rec.warm.is_set() and rec.received == 0
    rec.record(1, 0)
    rec.record(1, 0)
    rec.record(7, 0)
    assert rec.received == 1 and rec.extra == 2
    assert rec.ns[1] > 0 and rec.ns[0] == -1 and rec.ns[2] == -1


def test_the_echo_closes_while_pings_still_arrive() -> None:
    # a ping delivered on a zenoh thread while the echo is closed must neither make close()
    # fail ("RuntimeError: Already borrowed": undeclaring a publisher inside its put) nor be
    # echoed after it
    import threading
    import time

    from vfd_hal.transport import TransportConfig, open_session

    session = open_session(TransportConfig())
    try:
        for _ in range(20):
            echo = loop.Echo(session, "echoclose")
            pongs: list[int] = []
            sub = session.declare_subscriber("vfd/echoclose/bench/pong",
                                             lambda s, pongs=pongs: pongs.append(1))
            ping = session.declare_publisher("vfd/echoclose/bench/ping")
            stop = threading.Event()

            def flood(ping=ping, stop=stop) -> None:
                while not stop.is_set():
                    ping.put(b"x" * 64)

            th = threading.Thread(target=flood)
            th.start()
            deadline = time.monotonic() + 2.0
            while not pongs and time.monotonic() < deadline:
                time.sleep(1e-4)
            echo.close()                    # raised now and then before the lock
            time.sleep(0.05)                # the pongs put before it arrive
            n = len(pongs)
            time.sleep(0.05)                # pings still flooding: no pong any more
            stop.set()
            th.join()
            ping.undeclare()
            sub.undeclare()
            assert n > 0 and len(pongs) == n
    finally:
        session.close()


def test_the_echo_puts_every_nth_sample_as_an_event_first() -> None:
    # the baseline's events run at the detector's event rate, each before its pong, and are
    # the size of an encoded DetectionEvent (direct callbacks: delivered in put's order)
    from vfd_hal.transport import TransportConfig, direct_callback, open_session

    session = open_session(TransportConfig())
    got: list[tuple[str, int, int]] = []

    def on(name: str):
        def cb(sample) -> None:
            raw = sample.payload.to_bytes()
            got.append((name, loop._RAW.unpack_from(raw)[0], len(raw)))
        return direct_callback(cb)

    try:
        echo = loop.Echo(session, "echoev", direct=True, event_every=3)
        subs = [session.declare_subscriber(f"vfd/echoev/bench/{k}", on(k))
                for k in ("pong", "event")]
        ping = session.declare_publisher("vfd/echoev/bench/ping")
        for seq in range(-1, 10):
            ping.put(loop._raw_payload(seq, 0, 68))
        echo.close()
        for sub in subs:
            sub.undeclare()
        ping.undeclare()
    finally:
        session.close()
    events = [(seq, n) for name, seq, n in got if name == "event"]
    assert [seq for seq, _ in events] == [3, 6, 9]  # not the warm-up (−1) nor 0
    assert {n for _, n in events} == {loop._event_size()}
    assert [seq for name, seq, _ in got if name == "pong"] == list(range(-1, 10))
    for seq, _ in events:  # each event arrived before its sample's pong
        assert got.index(("event", seq, loop._event_size())) < got.index(("pong", seq, 68))
