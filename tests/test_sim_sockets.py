"""rig-sim over sockets (loopback TCP, Unix): frames whole when its host stops reading or hangs up
mid-frame, a closed socket read as a hung-up tty, the links' addresses as the drivers' URLs
name them, and ``hilctl run`` end to end on every transport."""

from __future__ import annotations

import errno
import json
import os
import re
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from hilctl.drivers.sim.ports import SlcanPort
from hilctl.drivers.sim.socket_link import SocketLink, TcpLink, UnixLink
from hilctl.drivers.socket_url import connect, socket_address
from hilctl.drivers.tty_read import SocketReader, reader_for
from hilctl.recording.trial_log import read_trial_log

_FRAME = re.compile(rb"t[0-9A-F]{3}([0-8])([0-9A-F]*)")
CR = b"\r"
_FLOOD_FRAMES = 20_000
PTY_BUFFER_BYTES = 4096  # N_TTY_BUF_SIZE
_MAX_FLOODS = 50  # ≈ 22 MB: a bounded link is full long before (it holds ≈ 100 KB)


def _assert_whole_lines(data: bytes) -> int:
    """The number of complete SLCAN frame lines in ``data``; fails on any torn one."""
    lines = data.split(CR)
    assert lines[-1] == b"", f"a partial line at the end: {lines[-1][:40]!r}"
    for line in lines[:-1]:
        match = _FRAME.fullmatch(line)
        assert match and len(match[2]) == 2 * int(match[1]), f"torn line {line!r}"
    return len(lines) - 1


def _flood(port: SlcanPort, n_frames: int = _FLOOD_FRAMES) -> None:
    """Four frames a tick, as the emulator sends a tick's replies."""
    frames = [(0x110 + k % 7, bytes([k % 256]) * (1 + k % 8)) for k in range(n_frames)]
    for k in range(0, n_frames, 4):
        port.send(frames[k:k + 4])


def _flood_until_full(port: SlcanPort) -> int:
    """Frames sent until the link dropped some (the host reads nothing meanwhile)."""
    for flood in range(1, _MAX_FLOODS + 1):
        _flood(port)
        if port.link.frames_dropped:
            return flood * _FLOOD_FRAMES
    raise AssertionError(f"{_MAX_FLOODS * _FLOOD_FRAMES} frames and none dropped: unbounded")


def _read_until(port: SlcanPort, host: socket.socket, lines: int, timeout_s: float = 30.0
                ) -> bytes:
    """Read the host side until ``lines`` lines came (a deadline only guards against a hang)."""
    data = bytearray()
    deadline = time.monotonic() + timeout_s
    while data.count(CR) < lines:
        assert time.monotonic() < deadline, f"only {bytes(data).count(CR)} of {lines} lines"
        port.receive()  # a tick of rig-sim: accepts, pushes out a partly written frame's tail
        if select.select([host], [], [], 0.01)[0]:
            data += host.recv(65536)
    return bytes(data)


LINKS = {"tcp": TcpLink, "unix": UnixLink}


@pytest.fixture(params=sorted(LINKS))
def link_kind(request) -> type[SocketLink]:
    return LINKS[request.param]


@pytest.fixture
def slcan_tcp(link_kind: type[SocketLink]) -> Iterator[SlcanPort]:
    port = SlcanPort(link_kind())
    port.adapter.bitrate, port.adapter.is_open = 1_000_000, True
    yield port
    port.close()


def test_a_full_link_drops_whole_frames_and_counts_them(slcan_tcp: SlcanPort) -> None:
    """Two floods with a read between them: the second one's frames follow the first one's last
    frame, which the full link may have taken only the head of."""
    host = connect(slcan_tcp.link.path, 5.0)
    try:
        slcan_tcp.receive()  # rig-sim's next tick accepts the connection
        data, sent = b"", 0
        for _ in (1, 2):
            sent += _flood_until_full(slcan_tcp)
            data += _read_until(slcan_tcp, host,
                                sent - slcan_tcp.link.frames_dropped - data.count(CR))
        assert _assert_whole_lines(data) == sent - slcan_tcp.link.frames_dropped
    finally:
        host.close()


def test_a_plain_unix_client_that_stops_reading_finds_no_more_than_rig_sims_buffer() -> None:
    """A client that bounds nothing (no SO_RCVBUF): on a Unix socket the queue is charged to
    rig-sim's send buffer, so what waits for the client is at most that
    (docs/reference/rig-sim.md)."""
    port = SlcanPort(UnixLink())
    port.adapter.bitrate, port.adapter.is_open = 1_000_000, True
    host = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        host.connect(socket_address(port.link.path)[1])
        port.receive()  # rig-sim's next tick accepts the connection
        _flood_until_full(port)
        host.setblocking(False)
        queued = bytearray()
        while select.select([host], [], [], 0)[0] and (chunk := host.recv(65536)):
            queued += chunk
        # no more than a pty holds (its line discipline's 4 KiB); without rig-sim's SO_SNDBUF
        # the kernel's default buffer queues more (4158 bytes measured on Linux 6)
        assert 0 < len(queued) < PTY_BUFFER_BYTES, len(queued)
    finally:
        host.close()
        port.close()


def test_a_host_that_hangs_up_mid_frame_does_not_tear_the_next_hosts_first_line(
        link_kind: type[SocketLink]) -> None:
    """A frame larger than the link holds is cut short by the hang-up; the next host gets
    only whole frames, from the first one sent after it connected."""
    link = link_kind()
    first = connect(link.path, 5.0)
    second = None
    try:
        link.read()  # accepts the first host
        link.write(b"t110" + b"8" + b"AB" * (1 << 19) + CR)  # ≈ 1 MB: taken only in part
        assert link._tail, "the precondition: a frame half written"
        first.close()
        second = connect(link.path, 5.0)
        frame = b"t12010A" + CR
        data = bytearray()
        deadline = time.monotonic() + 30.0
        while data.count(CR) < 100:
            assert time.monotonic() < deadline, f"{bytes(data[:80])!r}: too few lines"
            link.read()  # notices the hang-up, then accepts the second host
            link.write(frame)
            if select.select([second], [], [], 0.001)[0]:
                data += second.recv(65536)
        assert bytes(data[:data.rindex(CR) + 1]) == frame * data.count(CR)
    finally:
        for host in (first, second):
            if host is not None:
                host.close()
        link.close()


def test_a_closed_socket_reads_as_a_hung_up_tty() -> None:
    """Quiet is ``b""``; the peer's close is EIO, as a tty's hang-up is, not endless b""."""
    a, b = socket.socketpair()
    a.setblocking(False)
    reader = reader_for(a.fileno())
    try:
        assert isinstance(reader, SocketReader)
        assert reader.read() == b""
        b.sendall(b"t1101A\r")
        assert select.select([a], [], [], 10.0)[0]
        assert reader.read() == b"t1101A\r"
        b.close()
        with pytest.raises(OSError) as info:
            reader.read()
        assert info.value.errno == errno.EIO
    finally:
        a.close()


def test_a_unix_link_lives_in_a_directory_of_its_own_that_goes_with_it() -> None:
    link = UnixLink()
    family, path = socket_address(link.path)
    assert family == socket.AF_UNIX and isinstance(path, str)
    assert os.path.exists(path)
    link.close()
    assert not os.path.exists(os.path.dirname(path))


@pytest.mark.parametrize("url", ["unix://relative/path", "unix://", "unix:///" + "x" * 200,
                                 "socket://127.0.0.1", "socket://:80", "socket://h:0"])
def test_a_malformed_socket_url_is_refused_with_the_allowed_forms(url: str) -> None:
    with pytest.raises(ValueError, match=r"socket://HOST:PORT .*unix:///ABSOLUTE/PATH"):
        socket_address(url)


@pytest.mark.parametrize("transport", ["pty", "tcp", "unix"])
def test_hilctl_run_on_the_simulated_rig_over(transport: str, tmp_path) -> None:
    """A short trial end to end; timing budgets wide, so that only behaviour is asserted."""
    out = tmp_path / "trial.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "hilctl.cli", "run", "--rig", "sim", "--sim-transport", transport,
         "--duration-s", "1", "--out", str(out), "--json", "--overrun-policy", "skip",
         "--sample-timeout-ticks", "4000"],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["status"] == "done", result
    assert result["faults"] == [] and result["ring_drops"] == 0
    log = read_trial_log(out)
    rig = log.metadata["hilctl.rig"]
    assert rig["kind"] == "sim" and rig["transport"] == transport
    prefix = {"pty": "/dev/", "tcp": "socket://127.0.0.1:", "unix": "unix:///"}[transport]
    assert rig["can"]["channel"].startswith(prefix)
    assert rig["stimulator"]["port"].startswith(prefix)
    assert len(log.columns["tick"]) == 2000
    counts = log.columns["force_raw_counts"]
    assert counts.max() > counts.min()  # the load cell's noisy samples came through
