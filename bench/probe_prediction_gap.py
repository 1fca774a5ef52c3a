"""Why ``simulate --calibration`` predicted a lower apex than the lock-step HIL trial (issue 14).

One cell, one preparation with its *true* parameters (no fit), the same stimulation map on both
sides, so that only what lies between the tick and the muscle can differ. Each row installs one
VCM drive in the lock-step rig's plant and, where it says so, the same drive in the prediction,
and prints both steady apexes and their ratio:

* ``linear`` — the MTC moved linearly from one setpoint to the next over the tick: what the
  prediction assumed before it modelled the drive.
* ``step`` — an ideal drive that is at each setpoint at once.
* ``servo N Hz`` — the drive's second-order position loop (the simulated rig's: 150 Hz).

With the drive the same on both sides the ratio is 1.00 whatever the drive; the prediction with
the linear path against the rig's 150 Hz servo is the gap the issue measured. Figures only.

    python bench/probe_prediction_gap.py [--seed 2] [--gain 4] [--offset 0.1] [--duration-s 15]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from loop_helpers import ListRecorder, make_runtime

import hilctl.virtual_env.simulation as simulation
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import draw_preparation
from hilctl.virtual_env.servo import PositionServo, ServoParams


class LinearDrive(PositionServo):
    """Linear from where it was to each new setpoint over one tick (0.5 ms)."""

    __slots__ = ("_from_m", "_t_s", "_target_m")

    TICK_S = 0.5e-3

    def __init__(self, params: ServoParams, position_m: float = 0.0, **_: float) -> None:
        super().__init__(params, position_m)
        self._target_m, self._from_m, self._t_s = position_m, position_m, self.TICK_S

    def advance(self, target_m: float, duration_s: float) -> float:
        if target_m != self._target_m:
            self._target_m, self._from_m, self._t_s = target_m, self.position_m, 0.0
        self._t_s = min(self.TICK_S, self._t_s + duration_s)
        x = self._from_m + (target_m - self._from_m) * self._t_s / self.TICK_S
        self.velocity_m_per_s = (x - self.position_m) / duration_s
        self.position_m = x
        return x


class StepDrive(PositionServo):
    """At each setpoint at once."""

    __slots__ = ()

    def advance(self, target_m: float, duration_s: float) -> float:
        self.velocity_m_per_s = (target_m - self.position_m) / duration_s
        self.position_m = target_m
        return target_m


def hil_apex(trial: Trial, seed: int, drive: type[PositionServo], servo: ServoParams) -> float:
    """The steady apex of the lock-step trial with ``drive`` in its plant."""
    runtime, rig = make_runtime(coupling=CouplingParams(), seed=seed)
    plant = rig.sim.emulator.plant
    plant.servo = drive(servo, plant.position_m, travel_m=plant.config.travel_m)
    rec = ListRecorder()
    try:
        summary = runtime.run_trial(trial, rec)
    finally:
        runtime.close()
    metrics = trial_metrics(rec.columns(), trial.params, summary.status == "collapsed")
    return metrics["steady_apex_m"]


def predicted_apex(trial: Trial, seed: int, drive: type[PositionServo],
                   servo: ServoParams) -> float:
    """The steady apex of ``simulate`` on the true preparation with ``drive`` moving its MTC."""
    simulation.PositionServo = drive  # the prediction builds its drive by this name
    try:
        series = simulation.simulate(trial, draw_preparation(seed), CouplingParams().stimulation,
                                     servo)
    finally:
        simulation.PositionServo = PositionServo
    return trial_metrics(series.columns, trial.params, series.collapsed)["steady_apex_m"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--gain", type=float, default=4.0)
    parser.add_argument("--offset", type=float, default=0.1)
    parser.add_argument("--duration-s", type=float, default=15.0)
    args = parser.parse_args()
    trial = Trial(params=ModelParams(gain=args.gain, offset=args.offset),
                  duration_s=args.duration_s)
    rig_servo = ServoParams()
    fast = ServoParams(bandwidth_hz=1500.0, step_s=10e-6)
    rows = [  # (label, rig's drive, prediction's drive)
        ("rig servo 150 Hz, prediction linear (before)", (PositionServo, rig_servo),
         (LinearDrive, rig_servo)),
        ("both linear", (LinearDrive, rig_servo), (LinearDrive, rig_servo)),
        ("both step", (StepDrive, rig_servo), (StepDrive, rig_servo)),
        ("both servo 1500 Hz", (PositionServo, fast), (PositionServo, fast)),
        ("both servo 150 Hz (now)", (PositionServo, rig_servo), (PositionServo, rig_servo)),
    ]
    print(f"seed {args.seed} (true parameters), G_n {args.gain:g}, offset {args.offset:g}, "
          f"{args.duration_s:g} s")
    print(f"{'drive':<46} {'HIL mm':>8} {'predicted mm':>12} {'HIL/predicted':>13}")
    hils: dict[tuple, float] = {}
    predictions: dict[tuple, float] = {}
    for label, rig, prediction in rows:
        if rig not in hils:
            hils[rig] = hil_apex(trial, args.seed, *rig)
        if prediction not in predictions:
            predictions[prediction] = predicted_apex(trial, args.seed, *prediction)
        hil, predicted = hils[rig], predictions[prediction]
        print(f"{label:<46} {hil * 1e3:>8.1f} {predicted * 1e3:>12.1f} {hil / predicted:>13.3f}",
              flush=True)


if __name__ == "__main__":
    main()
