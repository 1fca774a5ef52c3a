"""FastSlcanBus parses what a Lawicel adapter sends: every complete line of a chunk at once,
frames in order, refusals and malformed lines counted, a partial line kept for the next read."""

import errno
import os
import pty
import select
import threading
import tty

import pytest
from can import CanOperationError

from hilctl.drivers.can.slcan_fast import FastSlcanBus


@pytest.fixture
def adapter():
    """A bus on a pty whose master plays the adapter: it answers the open sequence with CR."""
    master, slave = pty.openpty()
    tty.setraw(master)
    answered = threading.Event()

    def answer():
        seen = b""
        while seen.count(b"\r") < 3:  # C, S8, O
            chunk = os.read(master, 64)
            os.write(master, b"\r" * chunk.count(b"\r"))
            seen += chunk
        answered.set()

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    bus = FastSlcanBus(os.ttyname(slave))
    assert answered.wait(10)
    yield bus, master
    bus.shutdown()
    os.close(master)
    os.close(slave)


def _feed(bus, master, data: bytes, n_frames: int):
    """Write ``data`` as the adapter and read until ``n_frames`` frames have been parsed."""
    os.write(master, data)
    frames = []
    while len(frames) < n_frames:
        assert select.select([bus.fileno()], [], [], 10)[0], "the pty delivered nothing"
        frames += bus.recv_frames()
    return frames


def test_base_and_extended_frames_arrive_in_order_and_acks_are_skipped(adapter):
    bus, master = adapter
    frames = _feed(bus, master, b"z\rt1018000102030405060A\rT1ABCDEF02BEEF\rt7FF0\r", 3)
    assert frames == [(0x101, bytes.fromhex("000102030405060A"), False),
                      (0x1ABCDEF0, bytes.fromhex("BEEF"), True), (0x7FF, b"", False)]
    assert bus.adapter_errors == 0


def test_a_timestamp_after_the_data_is_ignored(adapter):
    bus, master = adapter
    assert _feed(bus, master, b"t2002ABCD1F2E\r", 1) == [(0x200, bytes.fromhex("ABCD"), False)]


@pytest.mark.parametrize("line", [b"t10G2ABCD", b"t1002AB", b"t1009" + b"00" * 9, b"T1234"])
def test_a_malformed_line_is_counted_and_the_next_frame_still_read(adapter, line):
    bus, master = adapter
    frames = _feed(bus, master, line + b"\rt1001FF\r", 1)
    assert frames == [(0x100, b"\xff", False)]
    assert bus.adapter_errors == 1


def test_a_refusal_is_counted_and_the_frames_around_it_read(adapter):
    bus, master = adapter
    frames = _feed(bus, master, b"t1001AA\r\at1001BB\r", 2)
    assert frames == [(0x100, b"\xaa", False), (0x100, b"\xbb", False)]
    assert bus.adapter_errors == 1


def test_a_partial_line_waits_for_its_end(adapter):
    bus, master = adapter
    assert _feed(bus, master, b"t1001AA\rt1002BB", 1) == [(0x100, b"\xaa", False)]
    assert _feed(bus, master, b"CC\r", 1) == [(0x100, b"\xbb\xcc", False)]


def test_a_ticks_frames_go_out_in_order_in_one_write(adapter, monkeypatch):
    bus, master = adapter
    writes = []
    real_write = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: writes.append(bytes(data)) or
                        real_write(fd, data))
    bus.send_frames([(0x201, bytes.fromhex("10270000")), (0x080, b"")])
    assert writes == [b"t201410270000\rt0800\r"]
    assert os.read(master, 64) == writes[0]


def test_an_adapter_gone_under_a_write_is_said_as_under_a_read(adapter, monkeypatch):
    """A pulled adapter makes the tty's write fail with EIO, as its read: the same words either
    way, whichever the loop tried first."""
    bus, _ = adapter

    def gone(fd, data):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "write", gone)
    with pytest.raises(CanOperationError, match="adapter disconnected"):
        bus.send_frame(0x201, bytes(4))
