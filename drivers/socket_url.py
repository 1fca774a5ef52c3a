"""``socket://HOST:PORT`` and ``unix://PATH``: a rig link over a socket instead of a tty.

``socket://`` is pyserial's URL form for TCP; ``unix://`` names a Unix-domain stream socket by
its absolute path, the form other tools (docker, for one) use. ``hilctl rig-sim --transport
tcp|unix`` serves its SLCAN adapter and stimulator this way. The drivers read and write the
connected socket's descriptor as they do a tty's: non-blocking, whole frames, and over TCP with
Nagle's algorithm off, since each write is one frame that must leave now.

Why three transports: a pty's bytes reach the reader through the kernel's tty flush worker
(:mod:`hilctl.drivers.tty_read`), a loopback TCP segment through the network stack's receive
softirq, which a busy machine defers to ``ksoftirqd``; both run at normal priority and a loaded
machine starves them for milliseconds. A Unix socket's ``send`` puts the bytes in the reader's
queue and wakes it in the sender's own context: nothing at normal priority stands in between.
"""

from __future__ import annotations

import socket
from typing import Any

TCP_SCHEME = "socket://"
UNIX_SCHEME = "unix://"
_FORMS = "socket://HOST:PORT with PORT in [1, 65535], or unix:///ABSOLUTE/PATH"
#: The longest path a Unix socket address holds (``sun_path``, less its terminating NUL).
_UNIX_PATH_MAX = 107
#: Each end's socket buffer (the kernel doubles it for its bookkeeping): about as much as a
#: pty holds, a few hundred ms of the rig's frames, so that a host that stopped reading between
#: trials does not come back to seconds of stale samples.
BUFFER_BYTES = 32 * 1024

Address = str | tuple[str, int]


def is_socket_url(address: str) -> bool:
    return address.startswith((TCP_SCHEME, UNIX_SCHEME))


def socket_address(url: str) -> tuple[socket.AddressFamily, Address]:
    """The family and address ``url`` names: (AF_UNIX, path) or (AF_INET, (host, port)), the
    host resolved only on connecting; ValueError saying the allowed forms if it is neither."""
    if url.startswith(UNIX_SCHEME):
        path = url.removeprefix(UNIX_SCHEME)
        if not path.startswith("/") or len(path.encode()) > _UNIX_PATH_MAX:
            raise ValueError(f"not {_FORMS} (at most {_UNIX_PATH_MAX} bytes)")
        return socket.AF_UNIX, path
    host, sep, port = url.removeprefix(TCP_SCHEME).rpartition(":")
    if not url.startswith(TCP_SCHEME) or not sep or not host or not port.isdigit() \
            or not 1 <= int(port) <= 65535:
        raise ValueError(f"not {_FORMS}")
    return socket.AF_INET, (host.strip("[]"), int(port))


def connect(url: str, timeout_s: float) -> socket.socket:
    """A connected, non-blocking socket to ``url``, its receive buffer bounded, Nagle off on
    TCP (OSError if nobody listens, ValueError if ``url`` is not one)."""
    family, address = socket_address(url)
    target: str | tuple[Any, ...] = address
    if isinstance(address, str):
        sock = socket.socket(family, socket.SOCK_STREAM)
    else:
        family, kind, proto, _, target = socket.getaddrinfo(*address,
                                                            type=socket.SOCK_STREAM)[0]
        sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, BUFFER_BYTES)  # before connect
        sock.settimeout(timeout_s)
        sock.connect(target)
    except BaseException:
        sock.close()
        raise
    configure_stream(sock)
    return sock


def configure_stream(sock: socket.socket) -> None:
    """Either end of a link: non-blocking, and on TCP each frame sent at once (Nagle off)."""
    if sock.family != socket.AF_UNIX:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setblocking(False)
