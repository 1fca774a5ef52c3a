"""The real-time loop in parts, after ros2_control's split of manager, controllers and hardware.

- :mod:`~hilctl.runtime.manager` — :class:`LoopRuntime`, the conductor: the lifecycle
  (UNCONFIGURED → INACTIVE → ACTIVE → FAULT), live changes queued for a tick boundary, status.
  It starts one :class:`~hilctl.runtime.trial.TrialRun` at a time.
- :mod:`~hilctl.runtime.trial` — a trial's state and its one tick loop:
  read → update → write → record, on absolute deadlines.
- :mod:`~hilctl.runtime.controllers` — what ``update()`` means for a trial: the hopper, or an
  isometric hold that pulses on a schedule.
- :mod:`~hilctl.runtime.approach` — bringing the VCM to the first length and locking the tick's
  phase onto the rig's before the first tick.
- :mod:`~hilctl.runtime.deadlines` — the tick grid: the next deadline, overruns, re-phasing.
- :mod:`~hilctl.runtime.command_handlers` — the command channel's requests, parsed and answered.
- :mod:`~hilctl.runtime.interfaces` — what the loop needs of the rig and the recorder.
- :mod:`~hilctl.runtime.status` — the states and outcomes, as enums, and a trial's summary.
"""
