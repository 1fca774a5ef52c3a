"""The compiled struct codecs agree with cantools byte for byte, and the DBC fits the bus."""

from __future__ import annotations

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilctl.drivers.can.budget import MAX_BUS_LOAD, bus_load, frame_bits_worst_case
from hilctl.drivers.can.codec import DEFAULT_DBC, DbcLayoutError, compile_message, load_codecs

DB = cantools.database.load_file(str(DEFAULT_DBC))
CODECS = load_codecs()


def _signal_values(message: cantools.database.Message) -> st.SearchStrategy[dict[str, int]]:
    """Any raw value each signal's bit width can carry (not only the DBC's nominal range)."""
    fields = {}
    for sig in message.signals:
        if sig.is_signed:
            fields[sig.name] = st.integers(-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1)
        else:
            fields[sig.name] = st.integers(0, (1 << sig.length) - 1)
    return st.fixed_dictionaries(fields)


def _assert_matches_cantools(message: cantools.database.Message) -> None:
    codec = compile_message(message)

    @settings(max_examples=300, derandomize=True, deadline=None)
    @given(_signal_values(message))
    def check(values: dict[str, int]) -> None:
        ours = codec.encode(*(values[s] for s in codec.signal_names))
        theirs = message.encode(values, strict=False)
        assert ours == theirs
        decoded = message.decode(theirs, decode_choices=False, scaling=False)
        assert codec.decode(theirs) == tuple(decoded[s] for s in codec.signal_names)

    check()


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_codec_matches_cantools_byte_for_byte(name: str) -> None:
    _assert_matches_cantools(DB.get_message_by_name(name))


def test_other_layouts_match_cantools_too() -> None:
    """Signed bit fields, padding, unsigned 24-bit and 32-bit fields: the compiler's other paths."""
    db = cantools.database.load_string(
        'VERSION ""\nBS_:\nBU_: A\nBO_ 5 Mixed: 8 A\n'
        ' SG_ a : 0|4@1- (1,0) [-8|7] "" A\n SG_ b : 4|3@1+ (1,0) [0|7] "" A\n'
        ' SG_ c : 16|24@1+ (1,0) [0|16777215] "" A\n SG_ d : 40|8@1- (1,0) [-128|127] "" A\n'
        ' SG_ e : 48|16@1+ (1,0) [0|65535] "" A\n'
        'BO_ 6 Wide: 4 A\n SG_ w : 0|32@1- (1,0) [-2147483648|2147483647] "" A\n',
        database_format="dbc")
    for message in db.messages:
        _assert_matches_cantools(message)


def test_required_frames_and_signals_exist() -> None:
    assert set(CODECS["VCM_Setpoint"].signal_names) >= {"position_um", "enable", "sequence"}
    assert set(CODECS["VCM_Status"].signal_names) >= {
        "position_um", "servo_state", "fault_bits", "sequence"}
    assert set(CODECS["LoadCell_Sample"].signal_names) >= {"raw_counts", "status_bits", "sequence"}


def test_unsigned_fields_wrap_and_signed_fields_are_range_checked() -> None:
    codec = CODECS["VCM_Setpoint"]
    assert codec.decode(codec.encode(-5, 1, 256 + 9)) == (-5, 1, 9)
    with pytest.raises(Exception, match=r"format requires|out of range"):
        codec.encode(40000, 1, 0)


def test_worst_case_frame_bits() -> None:
    assert frame_bits_worst_case(8) == 135  # docs/design/architecture.md: 111–135 µs at 1 Mbit/s
    assert frame_bits_worst_case(0) == 55


def test_dbc_bus_load_at_2khz_is_under_the_limit() -> None:
    load = bus_load(CODECS.values(), loop_hz=2000.0, bitrate=1_000_000)
    assert load == pytest.approx((95 + 105 + 105) * 2000 / 1e6)
    assert load <= MAX_BUS_LOAD


def test_unsupported_layout_is_refused() -> None:
    db = cantools.database.load_string(
        'VERSION ""\nBS_:\nBU_: A\nBO_ 1 Odd: 2 A\n SG_ x : 3|9@1+ (1,0) [0|511] "" A\n',
        database_format="dbc")
    with pytest.raises(DbcLayoutError, match=r"Odd: byte 0"):
        compile_message(db.get_message_by_name("Odd"))
