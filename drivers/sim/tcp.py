"""TCP links that ``hilctl rig-sim --transport tcp`` serves its devices on.

A pty's bytes reach its reader through the kernel's tty flush worker, a normal-priority kworker
that a loaded machine starves for milliseconds (docs/reliability.md); a loopback socket's
``send`` puts them in the reader's queue itself. Each link listens on its own ephemeral port of
127.0.0.1 and serves one connection at a time: when the host closes it, the next one is
accepted, as a pty's host may close and reopen the port. Frames are written whole or dropped
whole (:mod:`hilctl.drivers.sim.frame_link`); a frame cut short by a hang-up is not sent to the next
host. Both ends' buffers are bounded (:data:`hilctl.drivers.tcp_url.BUFFER_BYTES`), as a pty's are,
so a host that stops reading gets dropped frames, not seconds of stale ones.
"""

from __future__ import annotations

import socket

from hilctl.drivers.sim.frame_link import FrameLink
from hilctl.drivers.tcp_url import BUFFER_BYTES, SCHEME, no_delay
from hilctl.drivers.tty_read import SocketReader

HOST = "127.0.0.1"


class TcpLink(FrameLink):
    def __init__(self, host: str = HOST) -> None:
        super().__init__()
        self._listener = socket.create_server((host, 0), backlog=1)
        self._listener.setblocking(False)
        self.path = f"{SCHEME}{host}:{self._listener.getsockname()[1]}"
        self._conn: socket.socket | None = None
        self._reader: SocketReader | None = None

    def _connection(self) -> socket.socket | None:
        """The host's connection, accepted now if one is waiting (never blocks)."""
        if self._conn is None:
            try:
                conn, _ = self._listener.accept()
            except BlockingIOError:
                return None
            conn.setblocking(False)
            no_delay(conn)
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
