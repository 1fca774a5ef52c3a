"""Where a command writes: every output path is checked before the work starts.

A sweep that runs for an hour and then cannot write its results, or a trial whose file lands on
``/dev/full``, loses the work; a control socket bound over the user's file destroys it. So every
flag naming something a command makes goes through one of the checks below, as its argparse
``type`` (the check runs while the flags are read, before anything starts), and each problem is
one :class:`OutputPathError` naming the flag, the path and what is expected: the CLI prints it
and exits 2.

What is checked: the path's kind (a file, a directory, a Unix socket) and, when something
already stands there, that it is of that kind (never a directory for a file, never a device, a
FIFO or a live socket); that the directory it goes in exists (or, for a directory, that its
nearest existing ancestor does) and can be written — tried by creating and removing a scratch
file there, which is what answers for root too (``os.access`` says yes to root everywhere, but
``/proc``, ``/sys`` and read-only mounts still refuse the creation); and that every name in the
path is within the filesystem's limit (``NAME_MAX``, usually 255 bytes), the whole within
``PATH_MAX`` and, for a socket, within AF_UNIX's 108 bytes.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import socket
import stat
import tempfile
from pathlib import Path

from hilctl.echo import echo
from hilctl.input_files import file_kind

#: ``sun_path`` of ``struct sockaddr_un`` is 108 bytes on Linux, its terminating NUL included.
MAX_SOCKET_PATH_BYTES = 107


class OutputPathError(argparse.ArgumentTypeError, ValueError):
    """An output path the command cannot use; the message names the path and what is allowed.

    An ``ArgumentTypeError`` so that argparse, calling a check as a flag's ``type``, prints it as
    it is (``argument --out: ...``) and exits 2."""


class OutputFile:
    """A file the command creates or replaces: nothing there, or a regular file that is empty or
    begins with ``magic`` (one this kind of command made: a trial's MCAP, a report's HTML), in a
    writable directory. Anything else the user named is refused, never overwritten. An instance
    is the argparse ``type`` of an ``--out FILE``."""

    def __init__(self, magic: bytes, kind: str) -> None:
        self.magic = magic
        self.kind = kind
        self.__name__ = f"{kind} file"  # argparse names a type by it

    def __call__(self, text: str) -> Path:
        path = _named(text)
        st = _stat(path)
        if st is not None:
            if stat.S_ISDIR(st.st_mode):
                raise OutputPathError(f"{echo(text)} is a directory; expected a file to write")
            if not stat.S_ISREG(st.st_mode):
                raise OutputPathError(f"{echo(text)} is {file_kind(st.st_mode)}; expected a "
                                      "regular file to write (or a path where nothing stands)")
            if st.st_size and not self._made_by_us(path):
                raise OutputPathError(f"{echo(text)} exists and is not {self.kind} file; "
                                      "refusing to overwrite it: name a new file")
        _writable_directory(text, path.parent, "its directory")
        return path

    def _made_by_us(self, path: Path) -> bool:
        try:
            with path.open("rb") as f:
                return f.read(len(self.magic)).lower() == self.magic.lower()
        except OSError as exc:
            raise OutputPathError(f"{echo(str(path))}: cannot be read to check what it is "
                                  f"({os.strerror(exc.errno or 0)})") from None


#: ``--out`` of the commands that write a trial file (an MCAP file).
trial_file = OutputFile(b"\x89MCAP0\r\n", "an MCAP")
#: ``hilctl report --out``.
report_file = OutputFile(b"<!DOCTYPE html>", "an HTML")


class ExportOutput(OutputFile):
    """``hilctl export --out``: a file (NWB, MAT, one trial's Parquet) or a directory (CSV, a
    run's Parquet). Either is replaced only when an export made it: a file that begins with one
    of ``magics``, a directory holding nothing but files whose names end in ``member_suffixes``
    (an export's members). Anything else the user named is refused, never overwritten."""

    def __init__(self, magics: tuple[bytes, ...], member_suffixes: tuple[str, ...]) -> None:
        super().__init__(magics[0], "an export's")
        self.magics = magics
        self.member_suffixes = member_suffixes

    def __call__(self, text: str) -> Path:
        path = _named(text)
        st = _stat(path)
        if st is None or not stat.S_ISDIR(st.st_mode):
            return super().__call__(text)
        foreign = next((p.name for p in path.iterdir()
                        if not (p.is_file() and p.name.endswith(self.member_suffixes))), None)
        if foreign is not None:
            raise OutputPathError(f"{echo(text)} is a directory that is not an export's (it "
                                  f"holds {echo(foreign)}); refusing to replace it: name a new "
                                  "path")
        _writable_directory(text, path.parent, "its directory")
        return path

    def _made_by_us(self, path: Path) -> bool:
        try:
            with path.open("rb") as f:
                head = f.read(max(map(len, self.magics)))
        except OSError as exc:
            raise OutputPathError(f"{echo(str(path))}: cannot be read to check what it is "
                                  f"({os.strerror(exc.errno or 0)})") from None
        return head.startswith(self.magics)


#: ``hilctl export --out``: NWB (HDF5), Parquet and MATLAB level-5 files, CSV and Parquet
#: directories.
export_output = ExportOutput((b"\x89HDF\r\n\x1a\n", b"PAR1", b"MATLAB 5.0"),
                             (".parquet", ".csv", ".json"))


def output_dir(text: str) -> Path:
    """A directory the command writes into, made (with its parents) if missing: a directory or
    nothing, under a writable directory. The argparse ``type`` of ``--out DIR``, ``--plots``,
    ``--data-dir``."""
    path = _named(text)
    st = _stat(path)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise OutputPathError(f"{echo(text)} is {file_kind(st.st_mode)}; expected a directory")
        _writable_directory(text, path, "it")
        return path
    ancestor = path.parent
    while _stat(ancestor) is None:
        ancestor = ancestor.parent
    _writable_directory(text, ancestor, "the directory it would be made in,")
    return path


def socket_path(text: str) -> Path:
    """A Unix socket the command listens on: nothing there, or a stale socket (one nobody
    listens on) that :func:`claim_socket` replaces; never a file, a directory or a socket in
    use. The argparse ``type`` of ``--control-socket`` and ``hilctl loop --socket``."""
    path = _named(text)
    size = len(os.fsencode(text))
    if size > MAX_SOCKET_PATH_BYTES:
        raise OutputPathError(f"{echo(text)} is {size} bytes long; a Unix socket's path is at "
                              f"most {MAX_SOCKET_PATH_BYTES} bytes (AF_UNIX): choose a shorter "
                              "one, or a relative path")
    _check_socket_spot(text, path)
    _writable_directory(text, path.parent, "its directory")
    return path


def claim_socket(path: Path) -> None:
    """Make ``path`` free for ``bind``: check it again (:func:`socket_path`) and remove a stale
    socket, the only thing ever removed. ``bind`` itself never replaces a file, so a file put
    there after this check is refused, not destroyed."""
    socket_path(str(path))
    if _stat(path) is not None:  # a stale socket: _check_socket_spot refused everything else
        path.unlink()


def _check_socket_spot(text: str, path: Path) -> None:
    st = _stat(path)
    if st is None:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise OutputPathError(f"{echo(text)} is {file_kind(st.st_mode)}; refusing to replace it "
                              "with a socket: name a path where nothing stands")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:
        return  # stale: its listener is gone
    except OSError as exc:
        raise OutputPathError(f"{echo(text)}: a socket that cannot be probed "
                              f"({os.strerror(exc.errno or 0)}); refusing to replace it") from None
    finally:
        probe.close()
    raise OutputPathError(f"{echo(text)}: a socket another process listens on; refusing to "
                          "replace it")


def _named(text: str) -> Path:
    """``text`` as a path, refused if empty or if a name in it, or the whole, is longer than the
    filesystem allows (measured on the nearest directory that exists)."""
    if not text:
        raise OutputPathError("an empty path; expected a file or directory name")
    path = Path(text)
    anchor = path.parent
    while _stat(anchor) is None:
        anchor = anchor.parent
    name_max = _pathconf(anchor, "PC_NAME_MAX", 255)
    for name in path.parts:
        if len(os.fsencode(name)) > name_max:
            raise OutputPathError(f"{echo(text)}: the name {echo(name)} is "
                                  f"{len(os.fsencode(name))} bytes; the filesystem allows "
                                  f"{name_max}")
    path_max = _pathconf(anchor, "PC_PATH_MAX", 4096)
    if len(os.fsencode(os.path.abspath(text))) >= path_max:
        raise OutputPathError(f"{echo(text)}: the path is longer than the filesystem's "
                              f"{path_max} bytes")
    return path


def _writable_directory(text: str, directory: Path, what: str) -> None:
    st = _stat(directory)
    if st is None:
        raise OutputPathError(f"{echo(text)}: {what} {echo(str(directory))} does not exist")
    if not stat.S_ISDIR(st.st_mode):
        raise OutputPathError(f"{echo(text)}: {what} {echo(str(directory))} is "
                              f"{file_kind(st.st_mode)}, not a directory")
    try:
        with tempfile.TemporaryFile(dir=directory, prefix=".hilctl-write-check-"):
            pass
    except OSError as exc:
        raise OutputPathError(f"{echo(text)}: {what} {echo(str(directory))} cannot be written "
                              f"({os.strerror(exc.errno or errno.EACCES)})") from None


def _stat(path: Path) -> os.stat_result | None:
    """``os.stat`` of ``path``, None if nothing stands there (or it is a dangling link)."""
    try:
        return os.stat(path)
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        raise OutputPathError(f"{echo(str(path))}: a part of the path is a file, not a directory"
                              ) from None
    except OSError as exc:
        raise OutputPathError(f"{echo(str(path))}: {os.strerror(exc.errno or 0)}") from None


def _pathconf(directory: Path, name: str, default: int) -> int:
    with contextlib.suppress(OSError, ValueError):
        return os.pathconf(directory, name)
    return default
