"""Socket links that ``hilctl rig-sim --transport tcp|unix`` serves its devices on.

A pty's bytes reach its reader through the kernel's tty flush worker and a loopback TCP
segment through the network stack's softirq, both at normal priority, which a loaded machine
starves for milliseconds (docs/reliability.md); a Unix socket's ``send`` puts the bytes in the
reader's queue itself (:mod:`hilctl.drivers.socket_url`). Each link listens on its own address —
an ephemeral port of 127.0.0.1, or a socket file in a directory of its own — and serves one
connection at a time: when the host closes it, the next one is accepted, as a pty's host may
close and reopen the port. Frames are written whole or dropped whole
(:mod:`hilctl.drivers.sim.frame_link`); a frame cut short by a hang-up is not sent to the next
host. Both ends' buffers are bounded (:data:`hilctl.drivers.socket_url.BUFFER_BYTES`), as a pty's
are, so a host that stops reading gets dropped frames, not seconds of stale ones.
"""

from __future__ import annotations

import shutil
import socket
import tempfile
from pathlib import Path

from hilctl.drivers.sim.frame_link import FrameLink
from hilctl.drivers.socket_url import BUFFER_BYTES, TCP_SCHEME, UNIX_SCHEME, configure_stream
from hilctl.drivers.tty_read import SocketReader

HOST = "127.0.0.1"


class SocketLink(FrameLink):
    """A listening socket and the one host connected to it."""

    def __init__(self, listener: socket.socket, path: str) -> None:
        super().__init__()
        listener.setblocking(False)
        self._listener = listener
        self.path = path
        self._conn: socket.socket | None = None
        self._reader: SocketReader | None = None

    def _connection(self) -> socket.socket | None:
        """The host's connection, accepted now if one is waiting (never blocks)."""
        if self._conn is None:
            try:
                conn, _ = self._listener.accept()
            except BlockingIOError:
                return None
            configure_stream(conn)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
            self._conn, self._reader = conn, SocketReader(conn.fileno())
        return self._conn

    def _read_some(self) -> bytes:
        if self._connection() is None:
            return b""
        assert self._reader is not None  # set with the connection
        try:
            return self._reader.read()
        except OSError:  # the host closed (EIO) or reset the connection
            self._hang_up()
            return b""

    def _write_some(self, data: bytes) -> int:
        conn = self._connection()
        if conn is None:
            return 0
        try:
            return conn.send(data)
        except BlockingIOError:
            return 0
        except OSError:
            self._hang_up()
            return 0

    def _hang_up(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn = self._reader = None
        self._tail = b""

    def close(self) -> None:
        self._hang_up()
        self._listener.close()


class TcpLink(SocketLink):
    """On an ephemeral port of ``host``: ``socket://HOST:PORT``."""

    def __init__(self, host: str = HOST) -> None:
        listener = socket.create_server((host, 0), backlog=1)
        super().__init__(listener, f"{TCP_SCHEME}{host}:{listener.getsockname()[1]}")


class UnixLink(SocketLink):
    """On a socket file in a new private directory, removed with the link: ``unix://PATH``."""

    def __init__(self) -> None:
        self._dir = Path(tempfile.mkdtemp(prefix="hilctl-rig-"))
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            address = self._dir / "link.sock"
            listener.bind(str(address))
            listener.listen(1)
        except BaseException:
            listener.close()
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        super().__init__(listener, f"{UNIX_SCHEME}{address}")

    def close(self) -> None:
        super().close()
        shutil.rmtree(self._dir, ignore_errors=True)
