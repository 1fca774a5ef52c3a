"""The loop takes in what the rig sent while it waits for the deadline: the waiter's idle work
stops before the deadline, and a drained rig reads exactly the sample an undrained one does."""

import os
import tty

import pytest

from hilctl.drivers.config import StimulatorConfig
from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.drivers.stimulator.device import SerialStimulator
from hilctl.runtime import rt


class _FakeClock:
    """monotonic_ns advancing 1 µs per look, so the waiter's loop runs the same every time."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        self.now_ns += 1_000
        return self.now_ns


def test_idle_work_runs_in_the_spin_until_the_margin_before_the_deadline(monkeypatch):
    clock = _FakeClock()
    monkeypatch.setattr(rt.time, "monotonic_ns", clock)
    waiter = rt.DeadlineWaiter(spin_ns=1_000_000)  # all spin: the fake clock never sleeps
    deadline = 200_000
    called_at = []
    wake = waiter.wait_until(deadline, lambda: called_at.append(clock.now_ns))
    assert wake >= deadline
    assert called_at and max(called_at) < deadline - rt.IDLE_MARGIN_NS
    # one call per look at the clock, from the first look of the spin to the margin
    assert called_at == list(range(2_000, deadline - rt.IDLE_MARGIN_NS, 1_000))


def test_a_passed_deadline_gets_no_idle_work(monkeypatch):
    monkeypatch.setattr(rt.time, "monotonic_ns", _FakeClock())
    called = []
    rt.DeadlineWaiter().wait_until(0, lambda: called.append(1))
    assert called == []


def test_the_virtual_clock_does_no_idle_work():
    clock, called = rt.VirtualClock(), []
    assert clock.wait_until(500_000, lambda: called.append(1)) == 500_000
    assert called == []


@pytest.mark.parametrize("drains", [1, 3])
def test_a_drained_rig_reads_the_sample_an_undrained_one_does(drains):
    """Two identical rigs, each stepped the same; one is drained between its ticks."""
    rigs = [InProcessRig(seed=4), InProcessRig(seed=4)]
    ios = [rig.open() for rig in rigs]
    try:
        for io in ios:
            io.configure()
            io.activate()
        for k in range(200):
            for rig in rigs:
                rig.tick()
            if k % 2:  # a tick whose frames came in before the deadline
                for _ in range(drains):
                    ios[1].drain()
            plain, drained = ios[0].read(), ios[1].read()
            assert drained == plain, f"tick {k}"
            for io in ios:
                io.write(50.0 * (k % 7), True, pulse=k % 25 == 0)
        assert ios[1].can.loadcell_frames == ios[0].can.loadcell_frames > 150
    finally:
        for io, rig in zip(ios, rigs, strict=True):
            io.close()
            rig.close()


def test_a_stimulator_link_that_hangs_up_names_itself():
    """Drained while a reply is awaited, a hung-up stimulator port says which link it is (both
    links die together when a rig goes: the fault must name the one read first)."""
    master, slave = os.openpty()
    tty.setraw(slave)

    class Port:
        def fileno(self) -> int:
            return slave

    config = StimulatorConfig(port="/dev/pts/test")
    stimulator = SerialStimulator(Port(), config, ack_timeout_ticks=100, reply_read_ticks=4)
    try:
        stimulator.request_status()
        assert stimulator.pending == 1
        os.close(master)
        with pytest.raises(OSError, match=r"stimulator /dev/pts/test: disconnected"):
            stimulator.drain()
    finally:
        os.close(slave)
