"""The simulated CiA 401 I/O module, wired to the plant like the bench's: the load-cell
amplifier on analogue input 1 (0x6401:01), an isolated stimulator's TTL trigger on digital
output 1's bit 0 (0x6200:01) and its amplitude control on analogue output 1 (0x6411:01).

The stimulator is the analog-controlled kind a lab buys: a rising edge on its trigger input fires
one pulse at the width set on its front panel, at the amplitude its control input reads then. The
module's 16-bit converter keeps the top bits of the load-cell bridge's 24-bit counts.
"""

from __future__ import annotations

from hilctl.drivers.config import StimulatorConfig
from hilctl.drivers.sim.plant import Plant, PlantConfig

DIGITAL_OUTPUT, ANALOG_INPUT, ANALOG_OUTPUT = 0x6200, 0x6401, 0x6411
#: Where the bench's instruments are wired: (object, subindex) and the trigger's bit.
LOADCELL_INPUT = (ANALOG_INPUT, 1)
AMPLITUDE_OUTPUT = (ANALOG_OUTPUT, 1)
TRIGGER_OUTPUT, TRIGGER_BIT = (DIGITAL_OUTPUT, 1), 0
#: The analogue output's scale: ±10 V over a signed 16-bit count.
VOLTS_PER_COUNT = 10.0 / 32768
#: The stimulator's own pulse width (its front panel): the serial stimulator's default.
PULSE_WIDTH_S = StimulatorConfig.model_fields["pulse_width_us"].default * 1e-6
_ADC_BITS, _BRIDGE_BITS = 16, 24
_ADC_SHIFT = 1 << (_BRIDGE_BITS - _ADC_BITS)
_ADC_MIN, _ADC_MAX = -(1 << (_ADC_BITS - 1)), (1 << (_ADC_BITS - 1)) - 1


def loadcell_calibration(plant: PlantConfig) -> tuple[int, float]:
    """(offset counts, newtons per count) of the load cell as the module's input reads it:
    the plant's bridge calibration at 16 bits."""
    return round(plant.loadcell_offset_counts / _ADC_SHIFT), plant.loadcell_n_per_count * _ADC_SHIFT


class Cia401Io:
    """The module's application: its input sampled from the plant, its outputs driving it."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.reset()

    def reset(self) -> None:
        self.outputs = 0
        self.amplitude_counts = 0
        self.loadcell_counts = 0
        self.pulses = 0
        self.held_counts: int | None = None  # a converter that stopped: fault injection
        self._trigger_was_high = False

    def owns(self, index: int, subindex: int) -> bool:
        return (index, subindex) in (LOADCELL_INPUT, AMPLITUDE_OUTPUT, TRIGGER_OUTPUT)

    def read_object(self, index: int, subindex: int) -> int:
        if (index, subindex) == LOADCELL_INPUT:
            return self.loadcell_counts
        return self.amplitude_counts if index == ANALOG_OUTPUT else self.outputs

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if index == ANALOG_OUTPUT:
            self.amplitude_counts = value
        elif index == DIGITAL_OUTPUT:
            self.outputs = value

    @property
    def amplitude_v(self) -> float:
        return self.amplitude_counts * VOLTS_PER_COUNT

    def at_sync(self) -> None:
        """The outputs latched before this SYNC take effect: a rising trigger fires a pulse."""
        high = bool(self.outputs >> TRIGGER_BIT & 1)
        if high and not self._trigger_was_high:
            self.plant.pulse(max(0.0, self.amplitude_v), PULSE_WIDTH_S)
            self.pulses += 1
        self._trigger_was_high = high

    def after_step(self, now_s: float, sampled: bool = True) -> None:
        if not sampled:
            return
        counts, _over = self.plant.loadcell_counts()  # drawn even when held: same noise after
        if self.held_counts is not None:
            self.loadcell_counts = self.held_counts
            return
        self.loadcell_counts = max(_ADC_MIN, min(_ADC_MAX, round(counts / _ADC_SHIFT)))
