"""Reading a file the user names: a regular file only, and never more than a stated size.

``protocol plan --limits /dev/zero`` read until the machine ran out of memory, and a FIFO named as
a protocol or a ``.ddf`` hung the command until someone wrote to it. Every reader of a file the
user names (protocols and ``--limits``, rig files, calibrations, ``.ddf`` files, trial files for
``replay``, ``analyze``, ``report`` and ``recover``) goes through :func:`open_input` or
:func:`read_input`, which refuse by type from ``os.stat`` before anything is opened — a directory,
a FIFO, a character or block device (``/dev/zero``, ``/dev/urandom``), a socket, and a file of
``/proc`` or ``/sys``, whose sizes say 0 whatever they hold — then open with ``O_NONBLOCK`` (a
FIFO put there after the check does not block the open) and check the opened file again with
``fstat``, so what is read is what was checked. A file larger than its reader's limit is refused
by its size, and no read takes more than the limit and one byte.

Errors are :class:`InputFileError`, a ``ValueError`` naming the file and what is allowed; each
reader turns it into its own error type. This module imports nothing of ours, so every package
may use it.
"""

from __future__ import annotations

import argparse
import functools
import os
import stat
from pathlib import Path
from typing import BinaryIO

from hilctl.echo import echo

#: The trial file readers' limit (a real-time trial writes about 0.2 MB/s: 4 GiB is 5 h).
MAX_TRIAL_FILE_BYTES = 4 * 1024**3
#: An Aurora ``.ddf`` file (text, a few MB for a trial of seconds).
MAX_DDF_BYTES = 256 * 1024**2
#: A calibration's JSON file (a few KiB).
MAX_CALIBRATION_BYTES = 1024**2

#: Pseudo-filesystems whose files are not data: their sizes are 0 and reads can block or fail.
_PSEUDO_ROOTS = ("/proc", "/sys")


class InputFileError(ValueError):
    """A file the user named that cannot be read as input: ``what`` it was given as, its path,
    and the ``reason`` (what it is, and what is allowed), which a reader may put in its own
    message."""

    def __init__(self, what: str, path: str | Path, reason: str) -> None:
        self.reason = reason
        super().__init__(f"{what} {echo(str(path))}: {reason}")


def check_input(path: str | Path, what: str, max_bytes: int) -> os.stat_result:
    """``path``'s status if it is a regular file of at most ``max_bytes``; otherwise an
    :class:`InputFileError` saying what it is. Opens nothing."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputFileError(what, path, "no such file") from None
    except OSError as exc:
        raise InputFileError(what, path, _cannot_read(exc)) from None
    _refuse_special(path, what, st)
    if st.st_size > max_bytes:
        raise InputFileError(what, path, f"larger than {max_bytes} bytes (it has "
                                         f"{st.st_size}), the limit for this input")
    return st


def open_input(path: str | Path, what: str, max_bytes: int) -> BinaryIO:
    """``path`` opened for reading in binary, once :func:`check_input` passed and the opened
    file is checked to be the regular file that was (not one swapped in since)."""
    check_input(path, what, max_bytes)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise InputFileError(what, path, _cannot_read(exc)) from None
    try:
        _refuse_special(path, what, os.fstat(fd))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_input(path: str | Path, what: str, max_bytes: int) -> bytes:
    """The bytes of ``path``, at most ``max_bytes`` of them (a file that grew past the limit
    since its status was read is refused too)."""
    with open_input(path, what, max_bytes) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as exc:
            raise InputFileError(what, path, _cannot_read(exc)) from None
    if len(data) > max_bytes:
        raise InputFileError(what, path, f"larger than {max_bytes} bytes, the limit for this "
                                         "input")
    return data


def file_kind(mode: int) -> str:
    """What a file of ``mode`` is, in words: "a directory", "a FIFO", ..."""
    for test, words in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                        (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                        (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return words
    return "a special file"


def _refuse_special(path: str | Path, what: str, st: os.stat_result) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(what, path, f"is {file_kind(st.st_mode)}; expected a regular file")
    if st.st_dev in _pseudo_devices():
        raise InputFileError(what, path, f"is a file of {' or '.join(_PSEUDO_ROOTS)} (kernel "
                                         "state, not data); expected a regular file")


def _cannot_read(exc: OSError) -> str:
    return f"cannot be read ({os.strerror(exc.errno or 0)})"


@functools.cache
def _pseudo_devices() -> frozenset[int]:
    devices = set()
    for root in _PSEUDO_ROOTS:
        try:
            devices.add(os.stat(root).st_dev)
        except OSError:
            continue
    return frozenset(devices)


class InputDirError(InputFileError, argparse.ArgumentTypeError):
    """A directory flag naming something that is not a directory (argparse prints it as is)."""


def input_dir(text: str) -> Path:
    """A directory a command reads (a data directory it looks a calibration or a run up in): a
    directory, or nothing (as an empty one); never a file, a FIFO or a device. The argparse
    ``type`` of the reading commands' ``--data-dir``."""
    try:
        st = os.stat(text)
    except FileNotFoundError:
        return Path(text)
    except OSError as exc:
        raise InputDirError("directory", text, _cannot_read(exc)) from None
    if not stat.S_ISDIR(st.st_mode):
        raise InputDirError("directory", text, f"is {file_kind(st.st_mode)}; expected a "
                                               "directory")
    return Path(text)
