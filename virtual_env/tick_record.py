"""One tick of a trial: the record every layout in hilctl derives from.

The loop builds a :class:`TickRecord` by name each tick; the shared-memory ring packs it in field
order (integers as int64, the rest as float64); the recorder writes it as a ``/hil/tick`` message
whose JSON Schema comes from the same fields; the telemetry stream picks fields by name; an offline
trial's columns are the fields the model alone knows. Adding a field is one edit here.

Units are in the names (docs/design/architecture.md, Logging).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, NamedTuple, get_args, get_type_hints


@dataclass(frozen=True)
class Column:
    """What a field means, and whether an offline trial has it (``loop_only``: it does not)."""

    description: str
    loop_only: bool = False


class TickRecord(NamedTuple):
    tick: Annotated[int, Column("tick index k")]
    time_s: Annotated[float, Column("nominal time k·dt since trial start")]
    phase: Annotated[int, Column("0 FLIGHT, 1 STANCE, 2 EXT_FLIGHT, 3 COLLAPSED")]
    y_m: Annotated[float, Column("centre-of-mass height")]
    ydot_m_per_s: Annotated[float, Column("centre-of-mass velocity")]
    force_n: Annotated[float, Column("muscle force sample (calibrated load cell in HIL)")]
    l_mtc_m: Annotated[float, Column("muscle-tendon length of the virtual leg")]
    l_ce_m: Annotated[float, Column("fibre length (commanded/measured in HIL)")]
    activation: Annotated[float, Column("activation (0 when unknown in HIL)")]
    stim: Annotated[float, Column("stimulation u in [0, 1]")]
    model_time_s: Annotated[float, Column("model time (excludes extended flight)", True)]
    actual_time_s: Annotated[float, Column("monotonic wake time since trial start", True)]
    lateness_us: Annotated[float, Column("wake lateness against the deadline", True)]
    tet_us: Annotated[float, Column("tick execution time", True)]
    force_raw_counts: Annotated[int, Column("load-cell ADC counts", True)]
    encoder_um: Annotated[float, Column("measured VCM position", True)]
    l_cmd_m: Annotated[float, Column("commanded muscle length", True)]
    pulse: Annotated[int, Column("1 when a stimulus pulse was triggered this tick", True)]
    fault_bits: Annotated[int, Column("drive and sensor fault bits", True)]
    lag_ticks: Annotated[int, Column("setpoints sent since the one the drive last applied "
                                     "(0: the sample went round the loop in one period)", True)]
    pulse_amplitude_v: Annotated[float, Column("the pulse's amplitude (0 without one)", True)]


def _fields() -> dict[str, tuple[type, Column]]:
    hints = get_type_hints(TickRecord, include_extras=True)
    return {name: get_args(hints[name]) for name in TickRecord._fields}


#: Every field in record order: its Python type (int or float) and its :class:`Column`.
FIELDS: dict[str, tuple[type, Column]] = _fields()
#: The fields an offline trial has too, in record order.
MODEL_FIELDS: tuple[str, ...] = tuple(n for n, (_, c) in FIELDS.items() if not c.loop_only)
#: The fields only the real-time loop knows, in record order.
LOOP_FIELDS: tuple[str, ...] = tuple(n for n, (_, c) in FIELDS.items() if c.loop_only)
