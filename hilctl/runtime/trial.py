"""One trial on the loop: its state, and its one tick loop.

Each tick: wait for the deadline, *read* the rig, check the sample, *update* the controller,
check the command, *write* the rig, *record* the tick. The tick does no I/O but the drivers'
non-blocking reads and writes and one ``struct.pack_into`` into the shared-memory ring. The
virtual time advances exactly one dt per tick; lateness is measured and logged, never folded into
the model. A fault ends the trial with every tick up to and including the fault tick recorded.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from hilctl.runtime import phase_lock
from hilctl.runtime.controllers import Command, TickController
from hilctl.runtime.interfaces import RecordSink
from hilctl.runtime.safety import FaultReason, SafetyMonitor
from hilctl.runtime.status import TrialStatus, TrialSummary
from hilctl.runtime.timing import TickTimes
from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.tick_record import TickRecord

if TYPE_CHECKING:
    from hilctl.drivers.rig import RigSample
    from hilctl.runtime.manager import LoopRuntime


class TrialRun:
    """The state one trial owns, from its first tick to its summary."""

    def __init__(self, runtime: LoopRuntime, control: TickController, n_ticks: int,
                 recorder: RecordSink | None,
                 on_tick_boundary: Callable[[int], None] | None = None) -> None:
        self.runtime = runtime
        self.control = control
        self.n_ticks = n_ticks
        self.recorder = recorder
        self.on_tick_boundary = on_tick_boundary
        self.monitor = SafetyMonitor(runtime.limits, runtime.dt_s)
        self.summary = TrialSummary()
        self.times = TickTimes(n_ticks)
        self._drops_at_start = recorder.drops if recorder is not None else 0
        self._kept_last_tick = False

    # -- the tick loop ---------------------------------------------------------------------------

    def run_ticks(self) -> None:
        """Run the ticks until the trial's end, a collapse, a stop request or a fault."""
        rt = self.runtime
        rig, grid, waiter, dt = rt.rig, rt.grid, rt.waiter, rt.dt_s
        drain = rig.drain
        control, summary = self.control, self.summary
        zero_m = control.hil.zero_m
        se_length = None if control.hil.virtual else control.hil.muscle.se_length
        push = self.recorder.push_tick if self.recorder is not None else None
        recorder_gone = self.recorder.reader_gone if self.recorder is not None else None
        late_hist, tet_hist = rt.lateness, rt.tet
        lateness_arr, tet_arr = self.times.lateness_us, self.times.tet_us
        t0 = deadline = grid.first_deadline()
        last_setpoint = rt.setpoint_um
        track = (phase_lock.PhaseTracker(phase_lock.step_ns(grid.period_ns)).update
                 if rt.locked_phase is not None else None)
        is_prompt = phase_lock.is_prompt
        for k in range(self.n_ticks):
            if rt.pending:
                rt.apply_pending(self, k)
            monitor = self.monitor
            wake = waiter.wait_until(deadline, drain)
            sample = rig.read()
            force = sample.force_n
            model_time = control.model_time_s
            reason = FaultReason.ESTOP if rt.estop_requested else monitor.check_sample(
                force, sample.faults)
            if reason:
                cmd = control.held(last_setpoint)
            else:
                cmd = control.update(k, sample)
                reason = monitor.check_command(cmd.setpoint_um, last_setpoint, cmd.y_m)
                if reason:  # hold; no pulse
                    cmd = cmd._replace(setpoint_um=last_setpoint, pulse=False, amplitude_mv=None,
                                       stim=0.0)
            rig.write(cmd.setpoint_um, True, cmd.pulse, cmd.amplitude_mv)
            done = waiter()
            late_us = (wake - deadline) * 1e-3
            tet_us = (done - wake) * 1e-3
            lateness_arr[k] = late_us
            tet_arr[k] = tet_us
            late_hist.add(late_us)
            tet_hist.add(tet_us)
            rt.tick = k
            if push is not None and not push(record := self._record(
                    k, dt, cmd, sample, model_time, wake - t0, late_us, tet_us,
                    int(sample.faults) | int(reason), zero_m, se_length)):
                reason |= self._keep_last_tick(record)
            summary.ticks = k + 1
            if recorder_gone is not None and (lost := recorder_gone()) is not None:
                self.enter_fault(reason | FaultReason.RECORDER, k, sample, lost)
                return
            if reason:
                self.enter_fault(reason, k, sample)
                return
            last_setpoint = rt.setpoint_um = cmd.setpoint_um
            rt.phase = cmd.phase
            if cmd.phase == Phase.COLLAPSED:
                summary.status = TrialStatus.COLLAPSED
                self.event(k, "collapse", "the hopper fell below collapse_height_m")
                return
            if rt.stop_requested:
                summary.status = TrialStatus.ABORTED
                self.event(k, "stop", "stopped by the operator")
                return
            if self.on_tick_boundary is not None:
                self.on_tick_boundary(k)
            next_deadline = self._next_deadline(deadline, k, sample)
            if next_deadline is None:
                return
            deadline = next_deadline
            if track is not None:
                shift, share = track(is_prompt(sample))
                if shift:
                    deadline += shift
                    self.event(k, "phase_step",
                               f"{shift * 1e-3:+.0f} µs: {share:.0%} of the last "
                               f"{phase_lock.TRACK_WINDOW_TICKS} samples were prompt")

    @staticmethod
    def _record(k: int, dt: float, cmd: Command, sample: RigSample, model_time: float,
                since_start_ns: int, late_us: float, tet_us: float, fault_bits: int,
                zero_m: float, se_length: Callable[[float], float] | None) -> TickRecord:
        measured_m = zero_m + sample.position_um * 1e-6
        # the fibre length: measured directly (virtual SE) or the MTC minus the tendon's stretch
        l_ce = measured_m if se_length is None else measured_m - se_length(sample.force_n)
        return TickRecord(
            tick=k, time_s=k * dt, phase=cmd.phase, y_m=cmd.y_m, ydot_m_per_s=cmd.ydot_m_per_s,
            force_n=sample.force_n, l_mtc_m=cmd.l_mtc_m, l_ce_m=l_ce, activation=0.0,
            stim=cmd.stim, model_time_s=model_time, actual_time_s=since_start_ns * 1e-9,
            lateness_us=late_us, tet_us=tet_us, force_raw_counts=sample.raw_counts,
            encoder_um=sample.position_um, l_cmd_m=zero_m + cmd.setpoint_um * 1e-6,
            pulse=int(cmd.pulse), fault_bits=fault_bits, lag_ticks=sample.lag_ticks,
            pulse_amplitude_v=cmd.amplitude_mv * 1e-3 if cmd.amplitude_mv is not None else 0.0)

    def _next_deadline(self, deadline: int, k: int, sample: RigSample) -> int | None:
        """The next tick's deadline; a miss is an overrun, logged and judged by the overrun
        policy. None: it faulted."""
        deadline, missed = self.runtime.grid.advance(deadline)
        if not missed:
            return deadline
        self.summary.overruns += 1
        self.event(k, "overrun", f"{missed} period(s) missed")
        over = self.monitor.on_overrun(k)
        if over:
            self.enter_fault(over, k, sample)
            return None
        return deadline

    # -- how it ends -----------------------------------------------------------------------------

    def _keep_last_tick(self, record: TickRecord) -> FaultReason:
        """The ring refused ``record``: the recorder fell behind. Going on would leave a gap, so
        the tick goes into the ring's end reserve and the trial ends on a ``recorder`` fault."""
        assert self.recorder is not None
        self._kept_last_tick = self.recorder.push_last_tick(record)
        return FaultReason.RECORDER

    def enter_fault(self, reason: FaultReason, tick: int, sample: RigSample,
                    detail: str | None = None) -> None:
        fault = self.runtime.fault(reason, tick, sample, detail)
        self.summary.faults.append(fault)
        self.summary.status = TrialStatus.FAILED
        self.event(tick, "fault", fault)

    def event(self, tick: int, kind: str, detail: str | dict) -> None:
        if self.recorder is not None:
            self.recorder.push_event({"tick": tick, "kind": kind, "detail": detail})

    def finish(self) -> TrialSummary:
        """The summary, with the records the recorder never got; END goes to the recorder."""
        summary = self.summary
        self.times.n = summary.ticks
        summary.timing = self.times.summary()
        if summary.status == TrialStatus.RUNNING:
            summary.status = TrialStatus.DONE
        if self.recorder is not None:
            summary.ring_drops = (self.recorder.drops - self._drops_at_start
                                  - self._kept_last_tick)
            # a slot holds little: the full summary goes to metadata later
            self.recorder.push_end({"tick": summary.ticks, "status": summary.status.value,
                                    "overruns": summary.overruns,
                                    "faults": len(summary.faults),
                                    "ring_drops": summary.ring_drops})
        return summary
