"""A protocol's rests on each rig: the lock-step rig rests in model time with no wait, rig-sim is
told the unscaled rest over its rest channel, and an aborted run's resume hint keeps its rig."""

from __future__ import annotations

import io
import math
import os

import pytest

from hilctl.cli import _command_in, build_parser
from hilctl.commands.protocol import resume_argv
from hilctl.drivers.sim.rest_channel import RestChannel, rest_request
from hilctl.runs.rig_executor import RealtimeExecutor
from hilctl.runtime.rigs import sim_rig_process
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams


def test_a_lockstep_rest_recovers_the_whole_rest_without_waiting(monkeypatch):
    def no_wall_clock(seconds: float) -> None:
        raise AssertionError(f"the lock-step rig waited {seconds} s on the wall clock")

    monkeypatch.setattr("hilctl.runs.rig_executor.time.sleep", no_wall_clock)
    executor = RealtimeExecutor("lockstep", CouplingParams(), SafetyLimits(), realtime=False)
    try:
        runtime = executor._loop()
        preparation = runtime.rig.sim.emulator.plant.preparation  # type: ignore[attr-defined]
        preparation.fatigue_fast, preparation.fatigue_slow = 0.2, 0.3
        executor.rest(600.0, 600.0 / 60)  # a time-scaled rest: the preparation gets all 600 s
        p = preparation.params
        assert preparation.fatigue_fast == 0.2 * math.exp(-600.0 / p.recovery_fast_s)
        assert preparation.fatigue_slow == 0.3 * math.exp(-600.0 / p.recovery_slow_s)
    finally:
        executor.close()


def test_the_rest_channel_reads_requests_and_answers_each():
    read_end, write_end = os.pipe()
    out = io.StringIO()
    channel = RestChannel(read_end, out)
    try:
        assert channel.poll() == []  # nothing yet: never blocks
        os.write(write_end, rest_request(540.0) + b'{"rest_s": -1}\nnot json\n{"rest_s": 3')
        assert channel.poll() == [540.0, 0.0, 0.0]  # a bad line rests nothing, but is answered
        os.write(write_end, b"0}\n")
        assert channel.poll() == [30.0]  # a line split across reads is read whole
        channel.answer(540.0)
        assert out.getvalue() == '{"rested_s": 540.0}\n'
        os.close(write_end)
        assert channel.poll() == [] and channel.closed
    finally:
        os.close(read_end)


def test_rig_sim_answers_a_rest_once_its_preparation_has_rested():
    with sim_rig_process(CouplingParams()) as sim:
        sim.rest(540.0)  # raises unless rig-sim answers within its timeout
        sim.rest(0.5)
        assert sim.proc.poll() is None


@pytest.mark.parametrize("flags", [["--rig", "sim", "--time-scale", "60"],
                                   ["--rig", "lockstep", "--seed", "3",
                                    "--series-elastic", "virtual"]])
def test_the_resume_hint_keeps_the_flags_the_run_was_started_with(flags):
    argv = ["protocol", "run", "gain_set", *flags]
    args = build_parser(_command_in(argv)).parse_args(argv)
    hint = resume_argv(args, "RUN")
    assert hint[:4] == ["hilctl", "protocol", "run", "gain_set"]
    assert hint[-2:] == ["--resume", "RUN"]
    again = build_parser(_command_in(hint[1:])).parse_args(hint[1:])
    for name in ("rig", "time_scale", "seed", "series_elastic"):
        assert getattr(again, name) == getattr(args, name), name
