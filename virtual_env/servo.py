"""The VCM drive's position loop: how the muscle's length follows the loop's setpoints.

The loop sends one length setpoint per tick, a staircase; the drive's second-order position loop
turns it into the length the muscle actually has between the ticks. The simulated rig's plant
moves its VCM with it, and the prediction of a HIL trial (``simulate --calibration``) moves its
muscle with it too, because the preparation's apex depends on that within-tick path: moved
linearly from one setpoint to the next, the prediction ran 4 % below the lock-step rig's 150 Hz
drive, and an ideal drive (at each setpoint at once) hops 12 % higher than the linear path
(seed 2 with its true parameters, G_n 4, offset 0.1: bench/probe_prediction_gap.py).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field


class ServoParams(BaseModel):
    """A drive's position loop: natural frequency, damping and slew limit."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    bandwidth_hz: float = Field(150.0, gt=0.0, le=5000.0, description="natural frequency")
    damping: float = Field(0.7, gt=0.0, le=10.0)
    slew_m_per_s: float = Field(0.5, gt=0.0, le=10.0)
    step_s: float = Field(50e-6, gt=0.0, le=0.5e-3, description="integration step")


class PositionServo:
    """Position and velocity of the drive, advanced toward its setpoint by semi-implicit Euler,
    with the slew limit and, when given, hard stops at ±``travel_m``."""

    __slots__ = ("_two_zw", "_w2", "params", "position_m", "slew_limited", "travel_m",
                 "velocity_m_per_s")

    def __init__(self, params: ServoParams, position_m: float = 0.0,
                 travel_m: float = math.inf) -> None:
        omega = 2.0 * math.pi * params.bandwidth_hz
        self.params = params
        self._w2, self._two_zw = omega * omega, 2.0 * params.damping * omega
        self.travel_m = travel_m
        self.position_m = position_m
        self.velocity_m_per_s = 0.0
        self.slew_limited = False

    @property
    def constants(self) -> tuple[float, float, float, float, float]:
        """What :func:`servo_advance` takes after the duration, in its order."""
        return (self.params.step_s, self._w2, self._two_zw, self.params.slew_m_per_s,
                self.travel_m)

    def advance(self, target_m: float, duration_s: float) -> float:
        """Move toward ``target_m`` for ``duration_s``; the position then."""
        self.position_m, self.velocity_m_per_s, self.slew_limited = servo_advance(
            self.position_m, self.velocity_m_per_s, target_m, duration_s, *self.constants)
        return self.position_m


def servo_advance(x: float, v: float, target_m: float, duration_s: float, step_s: float,
                  w2: float, two_zw: float, slew: float, travel: float
                  ) -> tuple[float, float, bool]:
    """The drive at position ``x`` and velocity ``v`` moved toward ``target_m`` for
    ``duration_s`` in whole steps of at most ``step_s``: (position, velocity, whether the slew
    limit held it back)."""
    steps = max(1, round(duration_s / step_s))
    h = duration_s / steps
    limited = False
    for _ in range(steps):
        v += (w2 * (target_m - x) - two_zw * v) * h
        if v > slew or v < -slew:
            v = slew if v > 0 else -slew
            limited = True
        x += v * h
        if x > travel or x < -travel:
            x = travel if x > 0 else -travel
            v = 0.0
    return x, v, limited
