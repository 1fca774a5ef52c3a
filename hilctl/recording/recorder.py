"""The recorder: a process of its own that drains a :class:`~hilctl.recording.ring.TickRing` into
one MCAP.

It lives outside the loop because the MCAP writer costs 12–19 µs a message and stalls for
milliseconds on every chunk (docs/design/architecture.md, measured figures); the loop only pays a
``pack_into``. The
recorder is not real-time: it polls the ring, sleeping a few milliseconds when it is empty.

Crash safety: chunks are small (64 KiB) and the file is flushed to the OS at least every
``flush_every_ticks`` ticks (0.25 s of trial) and every 0.25 s of wall time, so a SIGKILL loses
well under a second; ``hilctl recover`` rebuilds the index of such a file.

One recorder records one trial: it finishes the file on the ring's END record, on SIGTERM, or when
its parent (the loop) dies — the last two leave a ``recorder_stopped`` event saying why. SIGINT is
ignored: a terminal's Ctrl-C reaches the loop's whole process group, and it is the loop's to act
on (it ends the trial, and END finishes the file with its summary).

It answers its start on stdout: :data:`READY_LINE`, or ``error: <why>`` if it cannot record.

    python -m hilctl.recording.recorder --ring NAME --out TRIAL.mcap --metadata-json FILE|-
                              [--dt-s DT] [--start-time-ns NS] [--parent-pid PID]
                              [--leave-cpu CPU]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

from hilctl import logs
from hilctl.children import python_argv
from hilctl.errors import UserError
from hilctl.recording.ring import TICK_RECORD_FIELDS, RecordKind, TickRing
from hilctl.recording.trial_log import (
    EVENTS_TOPIC,
    PARAMS_TOPIC,
    SUMMARY_METADATA,
    TICK_TOPIC,
    TrialLogWriter,
)
from hilctl.runtime.rt import leave_cpu, pinned_cpu
from hilctl.virtual_env.params import TICK_S

BATCH_RECORDS = 256
FLUSH_EVERY_TICKS = 500
FLUSH_EVERY_S = 0.25
IDLE_SLEEP_S = 0.003
_FINISH_TIMEOUT_S = 30.0
_READY_TIMEOUT_S = 30.0
#: What the recorder prints on stdout once it can no longer lose a record.
READY_LINE = b"recording\n"
_ERROR_PREFIX = b"error: "
log = logging.getLogger(__name__)


class RecorderStartError(UserError):
    """The recorder could not start recording a trial; the message is its own reason."""


class Recorder:
    """Drains one ring into one trial file. Use :meth:`run`, or :meth:`poll` to step it."""

    def __init__(self, ring: TickRing, out_path: str | Path,
                 metadata: Mapping[str, Mapping[str, Any]], dt_s: float = TICK_S,
                 start_time_ns: int | None = None,
                 flush_every_ticks: int = FLUSH_EVERY_TICKS) -> None:
        self._ring = ring
        self._log = TrialLogWriter(out_path, dt_s, start_time_ns)
        for name, values in metadata.items():
            self._log.write_metadata(name, values)
        self._log.flush()
        self._flush_every_ticks = flush_every_ticks
        self._unflushed_ticks = 0
        self._unflushed_records = 0
        self._last_flush_s = time.monotonic()
        self._reported_drops = 0
        self._last_tick = -1
        self.ticks_written = 0
        self.ended = False
        self._closed = False

    def poll(self) -> int:
        """Write one batch of records from the ring; returns how many there were (0: idle)."""
        records = self._ring.pop_batch(BATCH_RECORDS)
        drops = self._ring.drops  # read after the pop: covers every gap inside this batch
        gap_tick = None
        for kind, payload in records:
            if kind is RecordKind.TICK:
                tick = payload[0]
                if gap_tick is None and tick != self._last_tick + 1 and self._last_tick >= 0:
                    gap_tick = self._last_tick + 1
                self._write_tick(payload)
                self._last_tick = tick
            elif kind is RecordKind.PARAMS:
                self._log.write(PARAMS_TOPIC, payload["tick"], payload)
            elif kind is RecordKind.EVENT:
                self._log.write(EVENTS_TOPIC, payload["tick"], payload)
            elif kind is RecordKind.END:
                self._log.write_metadata(SUMMARY_METADATA, payload)
                self.ended = True
                break
        self._report_drops(drops, gap_tick, drained=len(records) < BATCH_RECORDS)
        self._unflushed_records += len(records)
        self._maybe_flush()
        return len(records)

    def _write_tick(self, values: tuple) -> None:
        record = dict(zip(TICK_RECORD_FIELDS, values, strict=True))
        try:
            self._log.write(TICK_TOPIC, values[0], record)
        except ValueError:  # a non-finite value: JSON has no NaN, so it is logged as null
            self._log.write(TICK_TOPIC, values[0], {
                k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in record.items()})
        self.ticks_written += 1
        self._unflushed_ticks += 1

    def _report_drops(self, drops: int, gap_tick: int | None, drained: bool) -> None:
        """One ``ring_full`` event per episode, at the first tick the ring refused.

        The refused pushes happened after every record then in the ring, so the gap lies at or
        after this batch: in it (a jump in the tick index) or, once the ring is drained, at its end.
        """
        new = drops - self._reported_drops
        if new <= 0 or (gap_tick is None and not drained):
            return
        tick = self._last_tick + 1 if gap_tick is None else gap_tick
        self._log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": "ring_full",
                                             "detail": {"dropped_records": new}})
        self._reported_drops = drops

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if self._unflushed_ticks >= self._flush_every_ticks or (
                self._unflushed_records and now - self._last_flush_s >= FLUSH_EVERY_S):
            self._log.flush()
            self._unflushed_ticks = self._unflushed_records = 0
            self._last_flush_s = now

    def run(self, should_stop: Callable[[], str | None] = lambda: None,
            idle_sleep_s: float = IDLE_SLEEP_S) -> None:
        """Record until END, or until ``should_stop()`` returns a reason; then finish the file."""
        reason = None
        while not self.ended:
            reason = should_stop()
            if reason:
                break
            if not self.poll():
                time.sleep(idle_sleep_s)
        while not self.ended and self.poll():  # what was published before the stop
            pass
        self.close(None if self.ended else reason)

    def close(self, reason: str | None = None) -> None:
        """Finish the file (summary, index); ``reason`` records why it ended without END."""
        if self._closed:
            return
        self._closed = True
        if reason:
            tick = self._last_tick + 1
            self._log.write(EVENTS_TOPIC, tick,
                            {"tick": tick, "kind": "recorder_stopped", "detail": reason})
        self._log.close()


def start_recorder_process(ring_name: str, out_path: str | Path,
                           metadata: Mapping[str, Mapping[str, Any]],
                           dt_s: float = TICK_S, start_time_ns: int | None = None
                           ) -> subprocess.Popen[bytes]:
    """Start ``python -m hilctl.recording.recorder`` for one trial; the metadata goes through its
    stdin. Without ``start_time_ns`` the file's time base is the recorder's clock when it opens it.

    Returns once the recorder is ready (about 0.25 s), so the loop's first tick is safe from a
    stop that comes at once. Stop it early with ``terminate()`` (SIGTERM: it drains the ring and
    finishes the file).
    """
    loop_cpu = pinned_cpu()
    proc = subprocess.Popen(
        python_argv("hilctl.recording.recorder", "--ring", ring_name, "--out", str(out_path),
                    "--metadata-json", "-", "--dt-s", repr(dt_s),
                    *([] if start_time_ns is None else ["--start-time-ns", str(start_time_ns)]),
                    "--parent-pid", str(os.getpid()),
                    *([] if loop_cpu is None else ["--leave-cpu", str(loop_cpu)])),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None  # both piped
    proc.stdin.write(json.dumps(metadata, allow_nan=False).encode())
    proc.stdin.close()
    _wait_ready(proc, proc.stdout, out_path)
    return proc


def _wait_ready(proc: subprocess.Popen[bytes], stdout: IO[bytes],
                out_path: str | Path) -> None:
    """Block until the recorder has attached the ring, opened the file and taken its signals.

    Before that a SIGTERM (the service stopping a dead loop's group) would kill it with nothing
    written, and a killed loop's resource tracker could unlink the ring before it is attached:
    the ticks of a trial that died in its first fraction of a second would be lost.
    """
    ready, _, _ = select.select([stdout], [], [], _READY_TIMEOUT_S)
    line = stdout.readline() if ready else b""
    stdout.close()
    if line == READY_LINE:
        return
    proc.kill()
    status = proc.wait()
    if line.startswith(_ERROR_PREFIX):
        reason = line[len(_ERROR_PREFIX):].decode(errors="replace").strip()
    elif ready:
        reason = f"it exited at start (exit status {status}; its message is on stderr above)"
    else:
        reason = f"it did not start within {_READY_TIMEOUT_S:g} s"
    raise RecorderStartError(f"recorder for {out_path}: {reason}")


class RecorderLink:
    """One trial's records on their way to its recorder process: the ring the loop pushes into
    (a :class:`~hilctl.runtime.interfaces.RecordSink`) and the process that drains it.

    The loop asks :meth:`reader_gone` every tick, so a recorder that dies mid-trial (killed, out
    of memory) ends the trial on a ``recorder`` fault on the tick it is seen: without that the
    ring would take the ticks nobody reads and the trial end ``done`` with a short, unfinished
    file. The check is one ``poll`` of a pidfd (readable once the process has exited), made
    after the tick's execution time is measured.
    """

    def __init__(self, ring: TickRing, process: subprocess.Popen[bytes], out_path: Path) -> None:
        self.ring, self.process, self.out_path = ring, process, out_path
        self.push_tick, self.push_last_tick = ring.push_tick, ring.push_last_tick
        self.push_params, self.push_event, self.push_end = (ring.push_params, ring.push_event,
                                                            ring.push_end)
        self._pidfd = os.pidfd_open(process.pid)
        self._exited = select.poll()
        self._exited.register(self._pidfd, select.POLLIN)

    @property
    def drops(self) -> int:
        return self.ring.drops

    def reader_gone(self) -> str | None:
        """Why the recorder is gone, short enough for the fault event's ring slot (the trial's
        summary then adds the file's count and the recovery command); None while it records."""
        if not self._exited.poll(0):
            return None
        return f"{exit_text(self.process.wait())} mid-trial: the trial file is unfinished"

    def close(self) -> None:
        os.close(self._pidfd)


def exit_text(status: int) -> str:
    """'the recorder exited with status 1' or '... was killed by SIGKILL'."""
    if status < 0:
        with contextlib.suppress(ValueError):
            return f"the recorder was killed by {signal.Signals(-status).name}"
    return f"the recorder exited with status {status}"


@contextlib.contextmanager
def recording(out_path: str | Path, metadata: Mapping[str, Mapping[str, Any]],
              dt_s: float = TICK_S, start_time_ns: int | None = None) -> Iterator[RecorderLink]:
    """A fresh ring with a recorder process draining it into ``out_path``, for one trial
    (stamped from ``start_time_ns``, by default the wall clock now).

    On exit the recorder is given the time to drain the ring and finish the file (it stops at
    the END record the loop pushes); if END never came it is stopped with SIGTERM, which also
    finishes the file: at once when the body raised, else after a timeout. How the recorder
    ended is then ``link.process.returncode``: :func:`hilctl.runtime.recorded.run_recorded`
    turns anything but 0 into the trial's ``recorder`` fault.
    """
    with TickRing.create() as ring:
        proc = start_recorder_process(ring.name, out_path, metadata, dt_s,
                                      time.time_ns() if start_time_ns is None else start_time_ns)
        link = RecorderLink(ring, proc, Path(out_path))
        try:
            yield link
        except BaseException:
            proc.terminate()  # the trial broke off: no END may come, so finish the file now
            raise
        finally:
            try:
                proc.wait(timeout=_FINISH_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.terminate()
                proc.wait(timeout=_FINISH_TIMEOUT_S)
            link.close()
            if proc.returncode != 0:
                log.warning("%s (%s)", exit_text(proc.returncode), out_path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hilctl.recording.recorder",
                                     description="Record one trial from a tick ring to MCAP.")
    parser.add_argument("--ring", required=True, help="shared-memory name of the tick ring")
    parser.add_argument("--out", required=True, metavar="TRIAL.mcap")
    parser.add_argument("--metadata-json", required=True, metavar="FILE",
                        help="JSON object: metadata record name -> object ('-' for stdin)")
    parser.add_argument("--dt-s", type=float, default=TICK_S, help="tick period")
    parser.add_argument("--start-time-ns", type=int, default=None,
                        help="log time of tick 0, ns since the Unix epoch (default: now)")
    parser.add_argument("--parent-pid", type=int, default=os.getppid(),
                        help="the loop's pid: finish the file when it is no longer our parent")
    parser.add_argument("--leave-cpu", type=int, default=None, metavar="CPU",
                        help="the loop's CPU, to run elsewhere")
    args = parser.parse_args(argv)
    logs.configure("recorder")
    if args.leave_cpu is not None:
        leave_cpu(args.leave_cpu)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop: list[str] = []
    signal.signal(signal.SIGTERM, lambda s, _f: stop.append(signal.Signals(s).name))
    def should_stop() -> str | None:
        if stop:
            return stop[0]
        return "producer exited without END" if os.getppid() != args.parent_pid else None

    try:
        ring = _attach(args.ring)
        recorder = Recorder(ring, args.out, _read_metadata(args.metadata_json), args.dt_s,
                            args.start_time_ns)
    except (ValueError, OSError) as exc:
        _answer_start(_ERROR_PREFIX + str(exc).encode(errors="replace") + b"\n")
        return 2
    _answer_start(READY_LINE)
    recorder.run(should_stop)
    log.info("%d ticks to %s, ring drops %d", recorder.ticks_written, args.out, ring.drops)
    ring.close()
    return 0


def _answer_start(line: bytes) -> None:
    sys.stdout.buffer.write(line)
    sys.stdout.buffer.flush()


def _attach(name: str) -> TickRing:
    try:
        return TickRing.attach(name)
    except FileNotFoundError:
        raise ValueError(f"--ring {name!r}: no such shared-memory ring") from None


def _read_metadata(source: str) -> dict[str, dict[str, Any]]:
    text = sys.stdin.read() if source == "-" else Path(source).read_text()
    try:
        metadata = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--metadata-json {source}: not JSON ({exc})") from None
    if not isinstance(metadata, dict) or not all(isinstance(v, dict) for v in metadata.values()):
        raise ValueError(f"--metadata-json {source}: expected an object of objects "
                         "(record name -> {key: value})")
    return metadata


if __name__ == "__main__":
    sys.exit(main())
