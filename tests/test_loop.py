"""The loop against the in-process rig: faults made safe within one tick, overrun policies,
live changes on one tick boundary, refusals, recovery without a restart."""

import itertools
import math

import pytest
from loop_helpers import ListRecorder, make_runtime

from hilctl.runtime.command_handlers import serve_command
from hilctl.runtime.manager import ParamError
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import LoopState
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.stimulation import StimCode

TRIAL = Trial(params=ModelParams(), duration_s=1.0)


def _stall(runtime, us: float) -> None:
    """A tick that runs ``us`` long: the virtual clock moves on while the tick still works."""
    runtime.waiter.now_ns += int(us * 1e3)


def _assert_made_safe_at(rec: ListRecorder, tick: int, reason: str) -> None:
    last = rec.ticks[-1]
    assert last.tick == tick, "the trial ends on the fault tick"
    assert [r.tick for r in rec.ticks] == list(range(tick + 1)), "every tick up to it is kept"
    assert last.stim == 0.0 and last.pulse == 0, "stimulation off on the fault tick"
    assert last.l_cmd_m == rec.ticks[-2].l_cmd_m, "VCM held on the fault tick"
    assert last.fault_bits >= 1 << 8
    faults = [e for e in rec.events if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["tick"] == tick
    assert faults[0]["detail"]["reason"] == reason


def _run(runtime, hook=None):
    rec = ListRecorder()
    summary = runtime.run_trial(TRIAL, rec, hook)
    return summary, rec


def _recovers(runtime) -> None:
    assert runtime.state == LoopState.FAULT
    runtime.recover()
    assert runtime.state == LoopState.INACTIVE
    summary, rec = _run(runtime)
    assert summary.status == "done" and len(rec.ticks) == TRIAL.ticks


@pytest.mark.parametrize(("name", "reason"), [
    ("estop", "estop"), ("vcm_range", "vcm_range"), ("over_range", "over_range"),
    ("non_finite", "non_finite"),
])
def test_a_fault_makes_the_rig_safe_on_the_next_tick_and_recovers(name, reason):
    runtime, rig = make_runtime()
    try:
        def hook(k):
            if k != 500:
                return
            if name == "estop":
                runtime.request_estop()
            elif name == "vcm_range":
                runtime.request_change({"travel_um": 1.0})
            elif name == "over_range":
                runtime.request_change({"force_max_n": 1e-6})
            else:
                rig.force_override = lambda _tick, _force: math.nan

        summary, rec = _run(runtime, hook)
        assert summary.status == "failed"
        _assert_made_safe_at(rec, 501, reason)
        rig.force_override = None
        if name in ("vcm_range", "over_range"):  # limits stay as set: put them back first
            runtime.request_change({"travel_um": 3000.0, "force_max_n": 4.5})
        _recovers(runtime)
    finally:
        runtime.close()


@pytest.mark.parametrize("faults", ["disconnect_after_s=0.3", "stuck_loadcell_after_s=0.3"])
def test_a_sensor_fault_stops_the_trial_safely(faults):
    runtime, _ = make_runtime(faults=faults)
    try:
        summary, rec = _run(runtime)
        assert summary.status == "failed"
        fault_tick = rec.ticks[-1].tick
        assert fault_tick < TRIAL.ticks - 1
        _assert_made_safe_at(rec, fault_tick, "sensor")
    finally:
        runtime.close()


def test_halt_policy_faults_on_the_first_overrun():
    runtime, _ = make_runtime(SafetyLimits(overrun_mode="halt"))
    try:
        summary, rec = _run(runtime, lambda k: _stall(runtime, 2000) if k == 300 else None)
        assert summary.faults[-1]["reason"] == "overruns"
        assert rec.ticks[-1].tick == 300 and summary.overruns == 1
    finally:
        runtime.close()


def test_allow_policy_tolerates_its_budget_then_faults():
    limits = SafetyLimits(overrun_mode="allow", allowed_overruns=1000, window_ticks=2000)
    runtime, _ = make_runtime(limits)
    try:
        summary, _ = _run(runtime,
                          lambda k: _stall(runtime, 1000) if k in (100, 200, 300) else None)
        assert summary.status == "done" and summary.overruns == 3
    finally:
        runtime.close()
    runtime, _ = make_runtime(SafetyLimits(overrun_mode="allow", allowed_overruns=0))
    try:
        summary, _ = _run(runtime, lambda k: _stall(runtime, 1000) if k == 100 else None)
        assert summary.status == "failed" and summary.faults[-1]["reason"] == "overruns"
    finally:
        runtime.close()


def test_skip_policy_counts_overruns_and_keeps_every_tick():
    runtime, _ = make_runtime(SafetyLimits(overrun_mode="skip"))
    try:
        summary, rec = _run(runtime, lambda k: _stall(runtime, 3000) if k in (100, 900) else None)
        assert summary.status == "done"
        assert summary.overruns == 2
        assert [r.tick for r in rec.ticks] == list(range(TRIAL.ticks))
        overruns = {e["tick"] for e in rec.events if e["kind"] == "overrun"}
        assert overruns == {100, 900}
        dt = TRIAL.params.dt_s
        assert [r[1] for r in rec.ticks[99:103]] == [k * dt for k in range(99, 103)]
        assert rec.ticks[101][11] - rec.ticks[100][11] > 4 * dt  # while the wall clock jumped
    finally:
        runtime.close()


def test_a_live_change_lands_on_one_tick_boundary():
    runtime, _ = make_runtime()
    applied = []
    try:
        _, rec = _run(runtime, lambda k: runtime.request_change(
            {"offset": 0.6, "gain": 0.0}, applied.append) if k == 700 else None)
        assert applied == [701]
        assert rec.params == [{"tick": 701, "changes": {"offset": 0.6, "gain": 0.0},
                               "source": "live"}]
        stance = [r for r in rec.ticks if r[2] == 1]
        assert all(r.stim == 0.6 for r in stance if r.tick >= 701)
        assert all(r.stim != 0.6 for r in stance if r.tick < 701)
    finally:
        runtime.close()


@pytest.mark.parametrize(("changes", "needle"), [
    ({"gain": -1.0}, "gain = -1.0"),
    ({"offset": 2.0}, "allowed [0, 1]"),
    ({"delay_ms": 0.3}, "whole number of ticks"),
    ({"mass_kg": 1.0}, "not changeable during a trial"),
    ({"travel_um": -5.0}, "travel_um = -5.0"),
])
def test_an_invalid_change_is_refused_and_changes_nothing(changes, needle):
    runtime, _ = make_runtime()
    try:
        before = (runtime.params, runtime.limits)
        with pytest.raises(ParamError, match=needle.replace("[", r"\[")):
            runtime.request_change(changes)
        assert runtime.pending == [] and (runtime.params, runtime.limits) == before
    finally:
        runtime.close()


def test_recover_refused_unless_in_fault():
    runtime, _ = make_runtime()
    try:
        with pytest.raises(ParamError, match="not in fault"):
            runtime.recover()
    finally:
        runtime.close()


def _approach_from(runtime, setpoint_um: float) -> None:
    """Start the next trial's approach from a VCM at ``setpoint_um``: at the lower stop, below
    the trial's first length (-2906 µm, the landing length): upwards all the way."""
    runtime.setpoint_um = setpoint_um


@pytest.mark.parametrize(("name", "reason"), [("estop", "estop"), ("over_range", "over_range")])
def test_a_fault_during_the_approach_holds_the_vcm_and_ends_the_trial_before_its_first_tick(
        name, reason):
    runtime, rig = make_runtime()
    answers, polls = [], []
    try:
        def idle_hook(_slack_ns):
            polls.append(len(rig.writes))
            if len(polls) == 50:
                if name == "estop":
                    serve_command(runtime, {"op": "estop"}, answers.append)
                else:
                    rig.force_override = lambda _tick, _force: 10.0
        runtime.idle_hook = idle_hook
        _approach_from(runtime, -3000.0)
        summary, rec = _run(runtime)
        assert summary.status == "failed" and summary.ticks == 0 and rec.ticks == []
        assert summary.faults[0]["reason"] == reason
        assert "before the first tick" in summary.faults[0]["detail"]
        assert [e["kind"] for e in rec.events] == ["fault"] and rec.end["tick"] == 0
        moving, after = rig.writes[:polls[49]], rig.writes[polls[49]:]
        assert moving[-1][0] > moving[0][0], "the VCM was on its way"
        assert after and all(w == moving[-1] for w in after), "held, no pulse, from the fault on"
        assert answers in ([], [{"ok": True, "tick": 1}])
        rig.force_override, runtime.idle_hook = None, None
        _recovers(runtime)
    finally:
        runtime.close()


def test_a_stop_during_the_approach_aborts_the_trial_with_no_tick():
    runtime, rig = make_runtime()
    try:
        runtime.idle_hook = lambda _slack_ns: serve_command(runtime, {"op": "stop_trial"},
                                                             lambda _answer: None)
        _approach_from(runtime, -3000.0)
        summary, rec = _run(runtime)
        assert summary.status == "aborted" and rec.ticks == []
        assert rig.writes == [(-2990.0, False), (-2980.0, False), (-2980.0, False)], (
            "the stop lands on the next held tick; the VCM stays where that tick sent it")
        assert rec.events[-1]["kind"] == "stop" and runtime.state == LoopState.INACTIVE
    finally:
        runtime.close()


def test_a_stall_during_the_approach_re_phases_instead_of_bursting():
    runtime, rig = make_runtime()
    read_ns = []
    try:
        def force_seen(_tick, force):
            read_ns.append(runtime.waiter.now_ns)
            return force
        rig.force_override = force_seen
        polls = []
        runtime.idle_hook = lambda _slack_ns: polls.append(
            _stall(runtime, 3000) if len(polls) == 20 else None)
        _approach_from(runtime, -3000.0)
        summary, _ = _run(runtime)
        assert summary.status == "done"
        gaps = [b - a for a, b in itertools.pairwise(read_ns)]
        assert min(gaps) >= runtime.grid.period_ns, "one read per period, even after the stall"
        stall = gaps.index(max(gaps))
        assert gaps[stall] >= 6 * runtime.grid.period_ns, "the stall happened"
        assert stall < len(read_ns) - TRIAL.ticks, "in the approach"
    finally:
        runtime.close()


def test_a_stop_asked_for_before_the_trial_begins_stops_it_in_the_approach():
    """The loop accepts a start before the trial runs: a stop in between is not lost."""
    runtime, _ = make_runtime()
    try:
        serve_command(runtime, {"op": "stop_trial"}, lambda _answer: None)
        summary, rec = _run(runtime)
        assert summary.status == "aborted" and summary.ticks == 0 and rec.ticks == []
        assert rec.events[-1]["kind"] == "stop" and runtime.state == LoopState.INACTIVE
        summary, rec = _run(runtime)  # the stop was for that trial only
        assert summary.status == "done" and len(rec.ticks) == TRIAL.ticks
    finally:
        runtime.close()


def test_a_calibration_a_run_made_codes_the_next_trials_never_the_running_one():
    runtime, _ = make_runtime()
    answers = []
    try:
        made = default_calibration().model_copy(update={"run_id": "20261217T210000-x-0a1b2c3d"})
        stimulation = made.stimulation_map(StimCode.RATE).model_dump(mode="json")
        serve_command(runtime, {"op": "set_stimulation", "stimulation": {"code": "nope"}},
                      answers.append)
        assert answers[-1]["ok"] is False and "code" in answers[-1]["error"]
        hook_answers = []
        summary, _ = _run(runtime, lambda k: k == 10 and serve_command(
            runtime, {"op": "set_stimulation", "stimulation": stimulation}, hook_answers.append))
        assert summary.status == "done"
        assert hook_answers[0]["ok"] is False and "between trials" in hook_answers[0]["error"]
        serve_command(runtime, {"op": "set_stimulation", "stimulation": stimulation},
                      answers.append)
        assert answers[-1] == {"ok": True, "tick": runtime.tick,
                               "calibration_id": made.run_id}
        assert runtime.status()["stimulation"] == {"code": "rate", "calibration_id": made.run_id}
        assert runtime.trial_metadata(TRIAL, None, "realtime")["hilctl.loop"]["coupling"][
            "stimulation"]["calibration_id"] == made.run_id
    finally:
        runtime.close()
