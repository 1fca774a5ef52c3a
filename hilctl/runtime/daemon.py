"""The loop process the operator service starts: one rig, trials on command, for its whole life.

Between trials it waits on its command socket (outputs safe, rig inactive); ``start_trial`` is
answered at once and the trial then runs on the 2 kHz loop, which keeps serving the socket in
the slack of each tick (set_params, estop, stop_trial, status). Each trial gets its own
shared-memory ring and recorder process, so a crashed trial never corrupts the next.
"""

from __future__ import annotations

import logging
import os
from functools import partial
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from hilctl.children import die_with_parent, lock_data_dir
from hilctl.drivers.rig import open_rig
from hilctl.protocols.runner import Provenance
from hilctl.recording.recorder import RecorderLink, RecorderStartError
from hilctl.runs.calibration import uncalibrated_bench
from hilctl.runtime.command_handlers import serve_command
from hilctl.runtime.command_socket import CommandServer
from hilctl.runtime.interfaces import RecordSink
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.recorded import run_recorded
from hilctl.runtime.rigs import (
    DEFAULT_SIM_PROTOCOL,
    DEFAULT_SIM_TRANSPORT,
    SimProtocol,
    Transport,
    rig_configuration,
)
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import LoopState, TrialStatus, TrialSummary
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import Trial, describe_validation_error

_IDLE_POLL_S = 0.005
log = logging.getLogger(__name__)


class LoopSettings(BaseModel):
    """The rig and the loop a real-time trial runs with: the service's loop process
    (:class:`LoopConfig`) and a single ``hilctl run`` (``RealtimeRunOptions``) alike."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rig: str = Field("sim", description="'sim', 'lockstep' or a bench configuration file")
    coupling: CouplingParams = Field(default_factory=CouplingParams)
    limits: SafetyLimits = Field(default_factory=SafetyLimits)
    seed: int = Field(0, description="the simulated rig's preparation and noise")
    faults: str = Field("", description="the simulated rig's fault injection")
    realtime: bool = True
    sample_timeout_ticks: int | None = Field(None, ge=1, le=100_000)
    lock_phase: bool = True
    keep_cpu_awake: bool = False
    shield_cpu: bool = Field(True, description="other tasks kept off the loop's CPU in trials")
    sim_transport: Transport = Field(DEFAULT_SIM_TRANSPORT,
                                     description="what carries the simulated rig's links")
    sim_protocol: SimProtocol = Field(DEFAULT_SIM_PROTOCOL,
                                      description="what the simulated rig speaks")


class LoopConfig(LoopSettings):
    """Everything the loop process is given, handed over whole as JSON (``hilctl loop
    --config-json``): the service builds it once, so nothing is rebuilt flag by flag."""

    socket_path: Path = Field(description="the command socket to create")
    data_dir: Path = Field(description="trial files must lie inside it")
    lock_fd: int | None = Field(None, ge=0, description=(
        "the data directory's lock, inherited from the service that took it before starting "
        "anything (else the loop takes it itself)"))


class LoopDaemon:
    def __init__(self, runtime: LoopRuntime, data_dir: Path, rig_meta: dict) -> None:
        self.runtime = runtime
        self.data_dir = data_dir.resolve()
        self.rig_meta = rig_meta
        self.pending: dict | None = None
        self.trial: dict | None = None
        self.last_trial: dict | None = None
        self.ring_name: str | None = None
        self.stopping = False
        self.exit_reason: str | None = None

    def handle(self, request: dict, answer) -> None:
        op = request.get("op")
        if op == "start_trial":
            self._start(request, answer)
        elif op == "shutdown":
            self.stopping = True
            self.runtime.request_stop()
            answer({"ok": True})
        elif op == "stop_trial" and self.trial is None and self.pending is None:
            answer({"ok": True, "tick": self.runtime.tick})  # nothing to stop: no stale stop
        elif op == "status":
            answer({"ok": True, **self.runtime.status(), "trial": self.trial,
                    "last_trial": self.last_trial, "ring": self.ring_name})
        else:
            serve_command(self.runtime, request, answer)

    def _start(self, request: dict, answer) -> None:
        if self.trial is not None or self.pending is not None:
            answer({"ok": False, "error": "start_trial: a trial is already running"})
            return
        if self.runtime.state != LoopState.INACTIVE:
            answer({"ok": False, "error": f"start_trial: the loop is {self.runtime.state}; "
                                          f"recover it first"})
            return
        try:
            trial = Trial.model_validate(request.get("trial") or {})
        except ValidationError as exc:
            answer({"ok": False, "error": describe_validation_error(exc)})
            return
        out = Path(str(request.get("out", ""))).resolve()
        if not out.is_relative_to(self.data_dir) or out.suffix != ".mcap":
            answer({"ok": False, "error": f"out = {str(out)!r}: must be an .mcap file inside "
                                          f"the data directory {str(self.data_dir)!r}"})
            return
        pulses = request.get("pulse_ticks")
        if pulses is not None and not (isinstance(pulses, list) and all(
                isinstance(k, int) and 0 <= k < trial.ticks for k in pulses)):
            answer({"ok": False, "error": f"pulse_ticks: must be a list of ticks in "
                                          f"[0, {trial.ticks}) (an isometric contraction)"})
            return
        amplitude_mv = request.get("pulse_amplitude_mv")
        if amplitude_mv is not None and not (isinstance(amplitude_mv, int)
                                             and 0 <= amplitude_mv <= 10_000):
            answer({"ok": False, "error": f"pulse_amplitude_mv = {amplitude_mv!r}: must be a "
                                          f"whole number of mV in [0, 10000]"})
            return
        try:  # a protocol trial's link to its run, for the file's metadata
            provenance = (None if request.get("protocol") is None
                          else Provenance.model_validate(request["protocol"]))
        except ValidationError as exc:
            answer({"ok": False, "error": describe_validation_error(exc)})
            return
        problem = None if pulses is not None else uncalibrated_bench(
            self.rig_meta.get("file", "sim") if self.rig_meta.get("kind") == "bench" else "sim",
            self.runtime.coupling.stimulation)
        if problem is not None:
            answer({"ok": False, "error": problem})
            return
        self.pending = {"id": str(request.get("trial_id") or out.stem), "trial": trial,
                        "out": out, "pulses": None if pulses is None else frozenset(pulses),
                        "amplitude_mv": amplitude_mv, "provenance": provenance}
        answer({"ok": True, "tick": 0})

    def serve(self, server: CommandServer) -> None:
        while not self.stopping:
            if self.pending is None:
                server.wait(_IDLE_POLL_S)
                server.poll(10**9)
                continue
            self._run(self.pending)

    def _name_ring(self, link: RecorderLink) -> None:
        self.ring_name = link.ring.name  # the service's telemetry reads the trial from it

    def _run_ticks(self, pending: dict, sink: RecordSink) -> TrialSummary:
        try:
            if pending["pulses"] is None:
                return self.runtime.run_trial(pending["trial"], sink)
            # isometric: VCM held, pulses on the given ticks
            return self.runtime.run_isometric(pending["trial"], pending["pulses"], sink,
                                              pending["amplitude_mv"])
        finally:
            self.ring_name = None

    def _run(self, pending: dict) -> None:
        trial, out = pending["trial"], pending["out"]
        out.parent.mkdir(parents=True, exist_ok=True)
        self.trial = {"id": pending["id"], "out": str(out), "started_tick": 0}
        self.pending = None
        metadata = self.runtime.trial_metadata(trial, self.rig_meta, "realtime")
        metadata["hilctl.trial"]["trial_id"] = pending["id"]
        if pending["provenance"] is not None:
            metadata["hilctl.protocol"] = pending["provenance"].model_dump(mode="json")
        try:
            summary = run_recorded(out, metadata, trial.params.dt_s,
                                   partial(self._run_ticks, pending), on_start=self._name_ring)
        except RecorderStartError as exc:  # no tick ran: the rig was never activated
            summary = TrialSummary(status=TrialStatus.FAILED, faults=[
                {"tick": 0, "reason": "recorder", "detail": str(exc)}])
        self.last_trial = {"id": pending["id"], "out": str(out), **summary.as_json(str(out))}
        self.trial = None
        if self.runtime.rig.link_error is not None:  # that port is gone: a fresh loop opens it
            self.exit_reason = f"rig link down ({self.runtime.rig.link_error})"
            self.stopping = True


def run_daemon(config: LoopConfig) -> int:
    die_with_parent()  # the service died, even by SIGKILL: the rig made safe, the trial finished
    config.data_dir.mkdir(parents=True, exist_ok=True)
    lock_fd = lock_data_dir(config.data_dir, config.lock_fd)  # one per data dir, rig-sim's too
    try:
        with rig_configuration(config.rig, config.coupling, config.seed, config.faults,
                               config.sample_timeout_ticks,
                               config.keep_cpu_awake,
                               config.sim_transport,
                               config.sim_protocol) as (rig_config, rig_meta):
            runtime = LoopRuntime(open_rig(rig_config), config.coupling, config.limits,
                                  realtime=config.realtime, lock_phase=config.lock_phase,
                                  keep_cpu_awake=config.keep_cpu_awake,
                                  shield_cpu=config.shield_cpu)
            runtime.configure()
            daemon = LoopDaemon(runtime, config.data_dir, rig_meta)
            server = CommandServer(config.socket_path, daemon.handle)
            runtime.idle_hook = server.poll
            try:
                daemon.serve(server)
            finally:
                server.close()
                runtime.close()
    finally:
        os.close(lock_fd)
    if daemon.exit_reason is not None:
        log.warning("exiting: %s", daemon.exit_reason)
        return 1
    return 0
