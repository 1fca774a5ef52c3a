"""The drivers against ``hilctl rig-sim`` as a real subprocess over real pseudo-terminals (and,
where the transport matters, over its loopback TCP links too).

The loop is paced at 2 kHz with absolute deadlines, but only behaviour is asserted: samples
streamed without gaps, the servo tracking its setpoint, every trigger acknowledged and seen by
the simulated muscle as a force rise, and a clean exit on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import select
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator

import can
import pytest

from hilctl.drivers.can.codec import default_codecs
from hilctl.drivers.config import rig_config
from hilctl.drivers.rig import RigIO, open_rig

TICKS = 4000  # 2 s at 2 kHz
PULSE_EVERY = 20  # 100 pulses/s, below f_max = 120
STIM_TICKS = range(1000, 3000)
#: The simulated preparation needs the calibration's 10 V to be maximally recruited.
SUPRAMAXIMAL = {"amplitude_mv": 10_000}


@contextlib.contextmanager
def rig_sim(*args: str) -> Iterator[dict]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hilctl.cli", "rig-sim", "--seed", "7", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line, f"rig-sim exited before it was ready: {proc.stderr.read()}"
        yield json.loads(line)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rest, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert proc.returncode == 0, err
    assert rest == ""  # exactly one line on stdout


def _setpoint_um(tick: int) -> float:
    if tick < 400:
        return 0.0
    if tick < 3400:
        return 300.0 * ((tick // 200) % 2)  # 100 ms steps between 0 and 300 µm
    return 400.0


def _settle_stimulator(io: RigIO) -> None:
    """Ask for the stimulator's status and wait (bounded) until every command is answered."""
    io.stimulator.request_status()
    deadline = time.monotonic() + 5.0
    while (io.stimulator.pending or io.stimulator.status is None) and time.monotonic() < deadline:
        select.select([io.stimulator.fileno()], [], [], 0.05)
        io.read()


@pytest.mark.parametrize(("transport", "prefix"), [("pty", "/dev/"),
                                                   ("tcp", "socket://127.0.0.1:")])
def test_ready_line_names_the_endpoints(transport: str, prefix: str) -> None:
    with rig_sim("--transport", transport) as ready:
        assert ready["can"]["interface"] == "slcan"
        assert ready["can"]["bitrate"] == 1_000_000
        assert ready["can"]["channel"].startswith(prefix)
        assert ready["stimulator"]["port"].startswith(prefix)
        assert ready["can"]["channel"] != ready["stimulator"]["port"]
        assert isinstance(ready["stimulator"]["baudrate"], int)
        rig_config({"can": ready["can"], "stimulator": ready["stimulator"]})  # both valid


def test_the_stimulator_link_is_sized_for_the_pulse_rate() -> None:
    with rig_sim("--f-max-pps", "1000") as ready:
        assert ready["stimulator"]["baudrate"] == 460_800
        config = rig_config({"can": ready["can"], "stimulator": {
            **ready["stimulator"], "max_pulse_rate_pps": 1000.0}})
    assert config.stimulator.max_pulse_rate_pps == 1000.0


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_closed_loop_2s_at_2khz(transport: str) -> None:
    with rig_sim("--transport", transport) as ready:
        # replies are late, never lost, on a pty: a budget of seconds keeps timing out of the test
        io = open_rig(rig_config({"can": ready["can"],
                                  "stimulator": {**ready["stimulator"], **SUPRAMAXIMAL},
                                  "timing": {"ack_timeout_ticks": 10_000}}))
        io.configure()
        io.activate()
        samples = []
        period_ns = 500_000
        deadline = time.monotonic_ns()
        for tick in range(TICKS):
            deadline += period_ns
            left_ns = deadline - time.monotonic_ns()
            if left_ns > 200_000:  # sleep most of the period, spin the rest
                time.sleep((left_ns - 150_000) * 1e-9)
            while time.monotonic_ns() < deadline:
                pass
            sample = io.read()
            io.write(_setpoint_um(tick), True, tick in STIM_TICKS and tick % PULSE_EVERY == 0)
            samples.append(sample)
        _settle_stimulator(io)
        can_rig, stim = io.can, io.stimulator
        io.close()

    assert can_rig.loadcell_frames > 1000  # streamed on the rig's own clock
    assert abs(can_rig.status_frames - can_rig.loadcell_frames) <= 2
    assert can_rig.sequence_gaps == 0  # neither ptys nor TCP lose bytes
    assert samples[-1].position_um == pytest.approx(400.0, abs=2.0)
    triggers = len([t for t in STIM_TICKS if t % PULSE_EVERY == 0])
    assert stim.triggers_sent == triggers
    assert stim.nacks == 0 and stim.ack_timeouts == 0 and stim.parser.crc_errors == 0
    assert stim.status.pulses_delivered == triggers
    rest = statistics.median(s.force_n for s in samples[200:900])
    stimulated = max(s.force_n for s in samples[1000:3000])
    assert stimulated - rest > 0.5  # a fused train: most of the preparation's 1.5 N
    assert samples[-1].force_n - rest < 0.05  # relaxed again after the train


def test_stock_python_can_slcan_connects_too() -> None:
    codec = default_codecs()["VCM_Setpoint"]
    status_id = default_codecs()["VCM_Status"].frame_id
    with rig_sim() as ready:
        bus = can.Bus(interface="slcan", channel=ready["can"]["channel"], bitrate=1_000_000,
                      sleep_after_open=0.0)
        try:
            bus.send(can.Message(arbitration_id=codec.frame_id, data=codec.encode(0, 1, 1),
                                 is_extended_id=False))
            msg = None
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and (msg is None or msg.arbitration_id != status_id):
                msg = bus.recv(0.1)
        finally:
            bus.shutdown()
    assert msg is not None and msg.arbitration_id == status_id


def test_faults_spec_is_checked_by_the_command() -> None:
    proc = subprocess.run([sys.executable, "-m", "hilctl.cli", "rig-sim", "--faults", "drop=2"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--faults drop = '2': must be a number in [0, 1]" in proc.stderr


def _short_loop(io: RigIO, ticks: int, pulse_every: int) -> list:
    samples = []
    deadline = time.monotonic_ns()
    for tick in range(ticks):
        deadline += 500_000
        left_ns = deadline - time.monotonic_ns()
        if left_ns > 0:
            time.sleep(left_ns * 1e-9)
        samples.append(io.read())
        io.write(0.0, True, tick % pulse_every == 0)
    return samples


def test_faults_cross_the_process_boundary() -> None:
    with rig_sim("--faults", "drop=0.05,nack=0.3") as ready:
        io = open_rig(rig_config({"can": ready["can"],
                                  "stimulator": {**ready["stimulator"], **SUPRAMAXIMAL}}))
        io.configure()
        io.activate()  # injected nacks hit triggers only, so arming succeeds
        _short_loop(io, 600, pulse_every=10)
        _settle_stimulator(io)
        counters = io.counters
        io.close()
    assert counters.sequence_gaps > 0
    assert counters.nacks > 0


def test_virtual_series_elastic_over_ptys() -> None:
    with rig_sim("--series-elastic", "virtual") as ready:
        io = open_rig(rig_config({"can": ready["can"],
                                  "stimulator": {**ready["stimulator"], **SUPRAMAXIMAL}}))
        io.configure()
        io.activate()
        samples = _short_loop(io, 600, pulse_every=20)
        io.close()
    fresh = [s.force_n for s in samples if s.fresh]
    assert max(fresh) - fresh[0] > 0.5  # the CE itself pulls on the load cell
