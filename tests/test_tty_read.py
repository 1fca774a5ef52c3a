"""Reads of a tty that take only what has arrived: sized by FIONREAD, capped, and a hung-up tty
is an error, not an endless run of empty reads."""

from __future__ import annotations

import contextlib
import errno
import os
import select
import tty

import pytest

from hilctl.drivers.tty_read import TtyReader


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(slave, False)
    yield master, slave
    for fd in (master, slave):
        with contextlib.suppress(OSError):  # a test may have closed it
            os.close(fd)


def _arrived(fd: int) -> None:
    """Block until the tty has input (select is the event, not a guess at a delay)."""
    assert select.select([fd], [], [], 10.0)[0]


def test_nothing_arrived_reads_empty(pty_pair):
    _, slave = pty_pair
    assert TtyReader(slave).read() == b""


def test_reads_what_arrived_up_to_the_limit(pty_pair):
    master, slave = pty_pair
    reader = TtyReader(slave)
    os.write(master, b"t1105" + b"0" * 10 + b"\r")
    _arrived(slave)
    assert reader.read(limit=4) == b"t110"
    assert reader.read() == b"5" + b"0" * 10 + b"\r"
    assert reader.read() == b""


def test_a_hung_up_tty_raises_eio(pty_pair):
    master, slave = pty_pair
    path = os.ttyname(slave)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.close(master)  # the adapter is gone
        with pytest.raises(OSError) as info:
            TtyReader(fd).read()
        assert info.value.errno == errno.EIO
    finally:
        os.close(fd)
