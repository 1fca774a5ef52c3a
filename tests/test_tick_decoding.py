"""Tick columns decoded by numpy's text reader are those of one ``json.loads`` per message.

hilctl/recording/trial_log.py reads ``/hil/tick`` messages that have the layout its writers give
through ``np.loadtxt`` and every other file through ``json.loads``; whichever path a file takes, its
columns must be the same: names, dtypes and bits.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hilctl.recording.trial_log import _tick_columns, _tick_values
from hilctl.virtual_env.tick_record import FIELDS, MODEL_FIELDS

NAMES = tuple(FIELDS)


def reference(messages: list[bytes]) -> dict[str, np.ndarray]:
    """What the reader gave before it had a fast path: each message decoded on its own."""
    records = [json.loads(m) for m in messages]
    columns = {n: np.array([r[n] for r in records]) for n in NAMES if n in records[0]}
    columns["tick"] = columns["tick"].astype(np.int64)
    columns["phase"] = columns["phase"].astype(np.int8)
    return columns


def assert_same(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    assert list(got) == list(expected)
    for name, column in expected.items():
        assert got[name].dtype == column.dtype, name
        if column.dtype == object:
            assert got[name].tolist() == column.tolist(), name
        else:
            assert got[name].tobytes() == column.tobytes(), name


def realtime_records(n: int, seed: int = 4) -> list[dict]:
    rng = np.random.default_rng(seed)
    records = []
    for k in range(n):
        values = {}
        for name, (kind, _) in FIELDS.items():
            if kind is int:
                values[name] = int(rng.integers(-5, 1 << 40))
            else:
                values[name] = float(rng.standard_normal() * 10.0 ** rng.integers(-300, 300))
        values["tick"], values["phase"] = k, k % 4
        records.append(values)
    return records


def dumps(records: list[dict]) -> list[bytes]:
    return [json.dumps(r, allow_nan=False).encode() for r in records]


def test_offline_records_take_the_fast_path_with_the_same_columns():
    records = [{n: (k if FIELDS[n][0] is int else k * 0.1 + 1e-17 * k) for n in MODEL_FIELDS}
               for k in range(500)]
    messages = dumps(records)
    assert _tick_values(messages) is not None
    assert_same(_tick_columns(messages), reference(messages))


def test_realtime_records_every_field_extreme_floats_and_large_ints():
    messages = dumps(realtime_records(400))
    assert _tick_values(messages) is not None
    assert_same(_tick_columns(messages), reference(messages))


def test_a_float_field_with_integer_values_later_is_float_as_before():
    records = realtime_records(50)
    records[30]["y_m"] = 3
    messages = dumps(records)
    assert_same(_tick_columns(messages), reference(messages))


@pytest.mark.parametrize("change", [
    "null", "float in an int field", "key order", "missing key", "extra key", "string",
    "nested object", "array", "no spaces", "bool",
])
def test_other_layouts_read_through_json_with_the_same_columns(change):
    records = realtime_records(60)
    r = records[41]
    if change == "null":  # the recorder's non-finite values: object columns, as before
        r["lateness_us"] = None
    elif change == "float in an int field":
        r["fault_bits"] = 2.0
    elif change == "key order":
        records[41] = {"time_s": r.pop("time_s"), **r}
    elif change == "missing key":
        del r["stim"]
    elif change == "extra key":
        r["spare"] = 1.5
    elif change == "string":
        r["stim"] = "0.5, \"y_m\": 1"
    elif change == "nested object":
        r["stim"] = {"a": 1}
    elif change == "array":
        r["stim"] = [1.0, 2.0]
    elif change == "bool":
        r["pulse"] = True
    messages = dumps(records)
    if change == "no spaces":
        messages[41] = json.dumps(r, separators=(",", ":")).encode()
    assert _tick_values(messages) is None
    refused = {"missing key": KeyError, "array": ValueError}.get(change)
    if refused is not None:  # the reader calls the file damaged, as before
        with pytest.raises(refused):
            reference(messages)
        with pytest.raises(refused):
            _tick_columns(messages)
        return
    assert_same(_tick_columns(messages), reference(messages))


def test_non_finite_literals_json_accepts_read_as_json_reads_them():
    records = realtime_records(20)
    records[5]["y_m"], records[6]["y_m"], records[7]["y_m"] = math.nan, math.inf, -math.inf
    messages = [json.dumps(r).encode() for r in records]
    assert_same(_tick_columns(messages), reference(messages))
