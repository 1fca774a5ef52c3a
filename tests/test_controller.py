"""The tick: delay line, phase machine order and tie-breaks, collapse, purity."""

import time

import pytest

from hilctl.virtual_env.controller import ControllerState, Event, HopperController, Phase
from hilctl.virtual_env.params import ModelParams, Trial


def _state(c: HopperController, y: float, ydot: float, phase: Phase) -> ControllerState:
    s = c.initial_state(Trial(params=c.params))
    s.y_m, s.ydot_m_per_s, s.phase = y, ydot, phase
    return s


def test_forty_tick_delay_is_exactly_forty_ticks():
    c = HopperController(ModelParams(delay_ms=20.0))
    assert c.delay_ticks == 40
    s = c.initial_state(Trial(params=c.params))
    delayed = []
    for k in range(120):
        f_del, _ = c.reflex(s, float(k + 1))
        s.tick += 1
        delayed.append(f_del)
    assert delayed[:40] == [0.0] * 40
    assert delayed[40:] == [float(k - 40 + 1) for k in range(40, 120)]


def test_zero_delay_passes_the_sample_through():
    c = HopperController(ModelParams(gain=1.0, offset=0.05, delay_ms=0.0))
    s = _state(c, 0.9, -0.1, Phase.STANCE)
    assert c.reflex(s, 0.75) == (0.75, pytest.approx(0.05 + 1.0 * 0.75 / 1.5))


def test_stimulation_is_clamped_and_zero_in_flight():
    c = HopperController(ModelParams(delay_ms=0.0, gain=10.0))
    stance = _state(c, 0.9, -0.1, Phase.STANCE)
    assert c.reflex(stance, 1.5)[1] == 1.0
    flight = _state(c, 1.1, 0.1, Phase.FLIGHT)
    assert c.reflex(flight, 1.5)[1] == 0.0
    low = HopperController(ModelParams(delay_ms=0.0, offset=0.0))
    assert low.reflex(_state(low, 0.9, 0.0, Phase.STANCE), -1.0)[1] == 0.0


def test_touchdown_needs_descent():
    c = HopperController(ModelParams())
    rising = _state(c, 0.98, 0.2, Phase.FLIGHT)
    assert c.transition(rising) == Event.NONE and rising.phase == Phase.FLIGHT
    falling = _state(c, 0.99, -0.2, Phase.FLIGHT)  # y = y_land counts (≤)
    assert c.transition(falling) == Event.TOUCHDOWN and falling.phase == Phase.STANCE


def test_takeoff_needs_ascent_and_freezes_the_leg():
    c = HopperController(ModelParams())
    s = _state(c, 0.99, 0.3, Phase.STANCE)
    assert c.transition(s) == Event.TAKEOFF
    assert s.phase == Phase.FLIGHT
    assert s.l_mtc_frozen_m == c.leg.mtc_length(0.99)
    sinking = _state(c, 0.995, -0.3, Phase.STANCE)
    assert c.transition(sinking) == Event.NONE and sinking.phase == Phase.STANCE


def test_extended_flight_holds_then_restores_the_touchdown_state():
    c = HopperController(ModelParams(t_ext_s=0.01))  # 20 ticks
    s = _state(c, 0.989, -1.1, Phase.FLIGHT)
    phases = []
    for _ in range(25):
        s, out = c.update(s, 0.0)
        phases.append((out.phase, out.event, out.y_m, out.ydot_m_per_s, out.stim))
    assert phases[0][:2] == (Phase.EXT_FLIGHT, Event.TOUCHDOWN)
    assert all(p[0] == Phase.EXT_FLIGHT and p[2] == 0.989 and p[3] == 0.0 and p[4] == 0.0
               for p in phases[:20])
    assert phases[20][:4] == (Phase.STANCE, Event.STANCE_START, 0.989, -1.1)
    assert s.model_time_s == pytest.approx(5 * c.dt_s)  # EXT_FLIGHT is outside model time


def test_collapse_is_checked_last_and_ends_the_trial():
    c = HopperController(ModelParams())
    s = _state(c, 0.1, -0.5, Phase.STANCE)
    assert c.transition(s) == Event.COLLAPSE and s.phase == Phase.COLLAPSED
    s = _state(c, float("nan"), 0.0, Phase.FLIGHT)
    assert c.transition(s) == Event.COLLAPSE
    s = _state(c, 0.5, float("inf"), Phase.STANCE)
    assert c.transition(s) == Event.COLLAPSE


def test_update_is_pure_and_reads_no_clock(monkeypatch):
    c = HopperController(ModelParams())
    a = _state(c, 0.95, -0.4, Phase.STANCE)
    a.delay_buf[:] = [0.01 * i for i in range(len(a.delay_buf))]
    b = a.copy()

    def no_clock(*_args):
        raise AssertionError("update() read the clock")

    for name in ("time", "monotonic", "perf_counter", "monotonic_ns", "perf_counter_ns"):
        monkeypatch.setattr(time, name, no_clock)
    for k in range(500):
        force = 0.3 + 0.001 * k
        a, out_a = c.update(a, force)
        b, out_b = c.update(b, force)
        assert out_a == out_b
    assert a == b


def test_copy_is_independent():
    c = HopperController(ModelParams())
    a = _state(c, 0.95, -0.4, Phase.STANCE)
    b = a.copy()
    c.update(a, 0.5)
    assert a != b and b.tick == 0 and b.delay_buf == [0.0] * 40


@pytest.mark.parametrize(("before_ms", "after_ms"), [(20.0, 10.0), (10.0, 20.0), (20.0, 0.0),
                                                     (0.0, 5.0)])
def test_a_live_delay_change_keeps_the_samples_it_needs(before_ms, after_ms):
    c = HopperController(ModelParams(delay_ms=before_ms))
    s = c.initial_state(Trial(params=c.params))
    for k in range(100):
        c.reflex(s, float(k + 1))
        s.tick += 1
    c = HopperController(ModelParams(delay_ms=after_ms))
    s.resize_delay(c.delay_ticks)
    d_old, d_new = round(before_ms * 2), round(after_ms * 2)
    for k in range(100, 160):
        f_del, _ = c.reflex(s, float(k + 1))
        s.tick += 1
        sample_tick = k - d_new
        known = d_new == 0 or sample_tick >= 100 - d_old
        assert f_del == (float(sample_tick + 1) if known else 0.0)
