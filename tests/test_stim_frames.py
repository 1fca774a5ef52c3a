"""Stimulator framing: CRC, round trips, and a parser that survives any byte stream."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilctl.drivers.stimulator.frames import (
    MAX_PAYLOAD,
    START,
    Frame,
    FrameParser,
    StimCommand,
    check_link_budget,
    crc16,
    encode_frame,
    frame_len,
    slowest_baudrate,
)

FUZZ = settings(max_examples=300, derandomize=True, deadline=None)
frames = st.builds(Frame, st.integers(0, 255), st.integers(0, 255),
                   st.binary(max_size=MAX_PAYLOAD))
#: The idle line after a burst: enough bytes to complete any candidate the parser is holding.
IDLE = bytes(frame_len(MAX_PAYLOAD))


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


def test_crc16_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE catalogue check value


def test_frame_layout() -> None:
    raw = encode_frame(7, StimCommand.TRIGGER)
    assert raw[:4] == bytes((START, 0, 7, StimCommand.TRIGGER))
    assert int.from_bytes(raw[4:], "little") == crc16(raw[1:4])
    with pytest.raises(ValueError, match="payload length = 17"):
        encode_frame(0, StimCommand.CONFIGURE, bytes(17))


@FUZZ
@given(st.lists(st.tuples(st.binary(max_size=40), frames), max_size=8), st.binary(max_size=40),
       st.lists(st.integers(0, 10_000), max_size=6))
def test_frames_embedded_in_garbage_are_all_recovered(pairs, tail, cuts) -> None:
    stream = b"".join(junk + encode_frame(f.seq, f.cmd, f.payload) for junk, f in pairs)
    stream += tail + IDLE
    parser = FrameParser()
    got = [f for chunk in _chunks(stream, cuts) for f in parser.feed(chunk)]
    want = [f for _, f in pairs]
    it = iter(got)  # every sent frame appears, in order (garbage may, rarely, pass a CRC too)
    assert all(any(g == w for g in it) for w in want)


@FUZZ
@given(st.binary(max_size=2000), st.lists(st.integers(0, 10_000), max_size=10))
def test_parser_never_raises_and_accounts_for_every_byte(data, cuts) -> None:
    parser = FrameParser()
    for chunk in _chunks(data, cuts):
        parser.feed(chunk)
    assert parser.discarded_bytes <= len(data)


def test_errors_are_counted_and_the_next_frame_survives() -> None:
    good = encode_frame(1, StimCommand.STATUS)
    bad = bytearray(encode_frame(2, StimCommand.TRIGGER))
    bad[-1] ^= 0xFF
    parser = FrameParser()
    out = parser.feed(b"\x00\x01" + bytes(bad) + bytes((START, 200)) + good)
    assert out == [Frame(1, StimCommand.STATUS, b"")]
    assert parser.crc_errors == 1
    assert parser.length_errors == 1
    assert parser.discarded_bytes == 2 + len(bad) + 2


def test_link_budget_refuses_slow_baud() -> None:
    check_link_budget(115200, 120.0)
    with pytest.raises(ValueError, match=r"stimulator.baudrate = 9600: too slow for 120 pulses/s"):
        check_link_budget(9600, 120.0)


def test_the_slowest_standard_rate_that_carries_the_pulse_rate() -> None:
    assert slowest_baudrate(120.0) == 115_200
    assert slowest_baudrate(1000.0) == 460_800  # 15 bytes per pulse at 50 % line use
    check_link_budget(slowest_baudrate(1000.0), 1000.0)
    with pytest.raises(ValueError, match=r"need ≥ 3000000 baud"):
        slowest_baudrate(10_000.0)
