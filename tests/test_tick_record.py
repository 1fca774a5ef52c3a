"""One tick record: the ring, the file's schema, the telemetry and the offline columns all take
their fields from hilctl.virtual_env.tick_record, so a field added there appears everywhere."""

import struct

from hilctl.api.telemetry_hub import STREAM_FIELDS
from hilctl.recording.ring import TICK_RECORD_FIELDS, TICK_STRUCT
from hilctl.recording.trial_log import TICK_SCHEMA
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.simulation import simulate
from hilctl.virtual_env.tick_record import FIELDS, LOOP_FIELDS, MODEL_FIELDS, TickRecord


def test_the_ring_packs_the_record_in_its_order_and_types():
    assert TickRecord._fields == TICK_RECORD_FIELDS
    codes = "".join("q" if kind is int else "d" for kind, _ in FIELDS.values())
    assert TICK_STRUCT.format == "<" + codes
    values = TickRecord(*(i if kind is int else i + 0.5
                          for i, (kind, _) in enumerate(FIELDS.values())))
    assert TickRecord(*TICK_STRUCT.unpack(TICK_STRUCT.pack(*values))) == values


def test_the_files_schema_is_the_record():
    assert list(TICK_SCHEMA["properties"]) == list(TickRecord._fields)
    assert TICK_SCHEMA["required"] == list(MODEL_FIELDS)
    for name, (kind, column) in FIELDS.items():
        assert TICK_SCHEMA["properties"][name] == {
            "type": "integer" if kind is int else "number", "description": column.description}
    assert set(MODEL_FIELDS).isdisjoint(LOOP_FIELDS)
    assert set(MODEL_FIELDS) | set(LOOP_FIELDS) == set(TickRecord._fields)


def test_the_telemetry_and_the_offline_columns_name_record_fields():
    assert set(STREAM_FIELDS) <= set(TickRecord._fields)
    series = simulate(Trial(duration_s=0.05))
    assert set(MODEL_FIELDS) <= set(series.columns) <= set(TickRecord._fields)


def test_every_field_has_a_type_and_a_unit_or_a_count_in_its_name():
    unitless = {"tick", "phase", "activation", "stim", "pulse", "fault_bits"}
    for name, (kind, _) in FIELDS.items():
        assert kind in (int, float)
        assert name in unitless or name.rsplit("_", 1)[-1] in {
            "s", "m", "n", "us", "um", "v", "counts", "ticks"} or name.endswith("_m_per_s"), name
    assert struct.calcsize("<" + "d" * len(FIELDS)) == TICK_STRUCT.size
