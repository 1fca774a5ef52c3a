"""``socket://HOST:PORT``: a rig link over TCP instead of a tty (pyserial's URL form).

``hilctl rig-sim --transport tcp`` serves its SLCAN adapter and stimulator this way, so that no
byte waits on the kernel's tty flush worker (:mod:`hilctl.drivers.tty_read`). The drivers read and
write the connected socket's descriptor as they do a tty's: non-blocking, and with Nagle's algorithm
off, since each write is one frame that must leave now, not when a later one fills a segment.
"""

from __future__ import annotations

import socket

SCHEME = "socket://"
_FORM = "socket://HOST:PORT with PORT in [1, 65535]"
#: Each end's socket buffer (the kernel doubles it for its bookkeeping): about as much as a
#: pty holds, a few hundred ms of the rig's frames, so that a host that stopped reading between
#: trials does not come back to seconds of stale samples.
BUFFER_BYTES = 32 * 1024


def is_socket_url(address: str) -> bool:
    return address.startswith(SCHEME)


def parse_socket_url(url: str) -> tuple[str, int]:
    """(host, port) of ``url``; ValueError saying the allowed form if it is not one."""
    host, sep, port = url.removeprefix(SCHEME).rpartition(":")
    if not url.startswith(SCHEME) or not sep or not host or not port.isdigit() \
            or not 1 <= int(port) <= 65535:
        raise ValueError(f"not {_FORM}")
    return host.strip("[]"), int(port)


def connect(url: str, timeout_s: float) -> socket.socket:
    """A connected, non-blocking socket to ``url``, Nagle off, its receive buffer bounded
    (OSError if nobody listens, ValueError if ``url`` is not one)."""
    host, port = parse_socket_url(url)
    family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, BUFFER_BYTES)  # before connect
        sock.settimeout(timeout_s)
        sock.connect(address)
    except BaseException:
        sock.close()
        raise
    no_delay(sock)
    sock.setblocking(False)
    return sock


def no_delay(sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
