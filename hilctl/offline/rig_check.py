"""A prediction held to the rig's limits: how the HIL trial it predicts would have ended.

``simulate --calibration`` predicts a HIL trial, but the rig runs a trial only while the loop's
safety check passes it: the VCM within its travel and its slew limit, the load cell within its
range. A prediction that leaves them is a trial the rig ends on a fault, so the prediction says
so in the trial's own words (``status`` ``failed``, ``faults`` with ``reason`` and ``tick``, as
``hilctl run --json``). The check is the loop's own (:class:`~hilctl.runtime.safety.SafetyMonitor`
with the same :class:`~hilctl.runtime.safety.SafetyLimits`), tick by tick, on the commands the
loop would send: the VCM's setpoint is the commanded length less the coupling's VCM zero, the
MTC's with the tendon on the rig, the fibre's (the MTC's less the tendon's length at the
measured force, the explicit coupling's) with the tendon in software.
"""

from __future__ import annotations

from hilctl.runtime.safety import FaultReason, SafetyLimits, SafetyMonitor, fault_name
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.hil import CouplingParams, SeriesElastic
from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.simulation import TrialSeries


def vcm_setpoints_um(series: TrialSeries, coupling: CouplingParams) -> list[float]:
    """The VCM setpoint of each tick of ``series`` as the loop would command it: tick k's
    command is the length the controller asks for at k + 1 (the last tick holds its own)."""
    l_mtc = [float(x) for x in series["l_mtc_m"]]
    commands = l_mtc[1:] + l_mtc[-1:]
    if coupling.series_elastic == SeriesElastic.VIRTUAL:
        se_length = HillMuscle(series.params).se_length
        commands = [length - se_length(float(force))
                    for length, force in zip(commands, series["force_n"], strict=True)]
    zero_m = coupling.zero_m
    return [(length - zero_m) * 1e6 for length in commands]


def rig_outcome(series: TrialSeries, coupling: CouplingParams,
                limits: SafetyLimits | None = None) -> tuple[TrialStatus, list[dict]]:
    """(status, faults) of the trial ``series`` predicts, on a rig with ``limits``: ``failed``
    with the first fault the loop's safety check would raise, else ``collapsed`` or ``done``."""
    monitor = SafetyMonitor(limits or SafetyLimits(), series.params.dt_s)
    setpoints = vcm_setpoints_um(series, coupling) if len(series) else []
    last = setpoints[0] if setpoints else 0.0  # the approach ends at the first command
    for k, (setpoint, force, y) in enumerate(zip(setpoints, series["force_n"], series["y_m"],
                                                 strict=True)):
        reason = monitor.check_sample(float(force), 0) or monitor.check_command(
            setpoint, last, float(y))
        if reason != FaultReason.NONE:
            return TrialStatus.FAILED, [{"tick": k, "reason": fault_name(reason),
                                         "detail": "predicted: the rig's safety check stops "
                                                   "the trial here"}]
        last = setpoint
    return (TrialStatus.COLLAPSED if series.collapsed else TrialStatus.DONE), []
