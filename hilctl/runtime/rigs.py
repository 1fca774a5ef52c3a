"""Which rig a run talks to: ``sim`` (a ``hilctl rig-sim`` child process) or a bench TOML file.

The simulated rig is a separate process speaking the real wire protocols over pseudo-terminals
or loopback TCP (``--sim-transport``); this module starts it, reads its one ready line, turns it
into a :class:`RigConfig`, and stops it afterwards. The sim's load-cell calibration is the
emulator's own, as a bench's would be read off its calibration sheet.
"""

from __future__ import annotations

import contextlib
import json
import selectors
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hilctl.children import child_env, python_argv
from hilctl.drivers.config import RigConfig, load_rig_config, rig_config
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.inprocess import LockstepRig
from hilctl.drivers.sim.lockstep_bus import lockstep_rig_class
from hilctl.drivers.sim.plant import PlantConfig
from hilctl.drivers.sim.process import DEFAULT_TRANSPORT, TRANSPORTS, Transport
from hilctl.drivers.sim.rest_channel import RESTED_KEY, rest_request
from hilctl.echo import echo
from hilctl.errors import UserError
from hilctl.virtual_env.hil import CouplingParams

if TYPE_CHECKING:
    from hilctl.recording.recorder import RecorderLink

#: ``--rig lockstep``: the rig emulator in-process, deterministic and faster than real time.
LOCKSTEP = "lockstep"
#: The rigs whose preparation is simulated (``offline``: protocol runs on the pure model).
SIMULATED_RIGS = ("sim", LOCKSTEP, "offline")
#: ``--sim-transport``: what carries the simulated rig's links (``hilctl rig-sim --transport``).
SIM_TRANSPORTS: tuple[Transport, ...] = tuple(TRANSPORTS)
DEFAULT_SIM_TRANSPORT = DEFAULT_TRANSPORT


def bench_file(rig: str | None) -> Path | None:
    """The bench's configuration file ``rig`` names, or None for a simulated rig (or a path
    where nothing stands, which ``rig_configuration`` refuses as such; anything else that stands
    there, a directory or a device, is the rig file loader's to refuse by its type)."""
    if rig is None or rig in SIMULATED_RIGS or not Path(rig).exists():
        return None
    return Path(rig)
_READY_TIMEOUT_S = 30.0
_SIM_SAMPLE_TIMEOUT_TICKS = 100  # 50 ms: above the VM's throttling stalls (15–20 ms)


@contextlib.contextmanager
def rig_configuration(rig: str, coupling: CouplingParams, seed: int = 0, faults: str = "",
                      sample_timeout_ticks: int | None = None, keep_cpu_awake: bool = False,
                      sim_transport: Transport = DEFAULT_SIM_TRANSPORT
                      ) -> Iterator[tuple[RigConfig, dict]]:
    """Yield (rig configuration, description for the trial metadata) for ``--rig``.

    ``sample_timeout_ticks`` overrides the configuration's sensor-timeout budget;
    ``keep_cpu_awake`` asks the simulated rig to keep its CPU awake while driven (a bench's rig
    is hardware, with its own clock); ``sim_transport`` is what carries the simulated rig's
    links (a bench's are its devices).
    """
    if rig != "sim":
        path = Path(rig)
        if not path.exists():
            raise UserError(f"--rig {echo(rig)}: not 'sim' and no such configuration file")
        config = load_rig_config(path)
        if config.stimulator.max_pulse_rate_pps < coupling.f_max_pps:
            raise UserError(
                f"f_max_pps = {coupling.f_max_pps:g}: above the stimulator's "
                f"stimulator.max_pulse_rate_pps = {config.stimulator.max_pulse_rate_pps:g} in "
                f"{rig} (the calibration's maximal rate; raise the limit if the link carries it)")
        if sample_timeout_ticks is not None:
            config = rig_config({**config.model_dump(), "timing": {
                **config.timing.model_dump(), "sample_timeout_ticks": sample_timeout_ticks}})
        yield config, {"kind": "bench", "file": str(path), **config.model_dump(mode="json")}
        return
    with sim_rig_process(coupling, seed, faults, keep_cpu_awake, sim_transport) as sim:
        yield sim_rig_configuration(sim, coupling, sample_timeout_ticks)


def sim_rig_configuration(sim: SimRigProcess, coupling: CouplingParams,
                          sample_timeout_ticks: int | None = None) -> tuple[RigConfig, dict]:
    """(rig configuration, description for the trial metadata) of a running rig-sim."""
    ready = sim.ready
    config = rig_config({
        "can": {"interface": ready["can"]["interface"], "channel": ready["can"]["channel"],
                "bitrate": ready["can"]["bitrate"]},
        "stimulator": {"port": ready["stimulator"]["port"],
                       "baudrate": ready["stimulator"]["baudrate"],
                       "max_pulse_rate_pps": coupling.f_max_pps,
                       "amplitude_mv": round(coupling.stimulation.amplitude_v * 1e3)},
        "load_cell": PlantConfig().load_cell_section(),
        # a pty's tty worker runs at normal priority, with tails of ≈ 5 ms
        # (docs/design/architecture.md); kept for tcp, so that the two compare
        "timing": {"sample_timeout_ticks": sample_timeout_ticks or _SIM_SAMPLE_TIMEOUT_TICKS},
    })
    return config, {"kind": "sim", "seed": sim.seed, "faults": sim.faults,
                    "transport": sim.transport, "series_elastic": coupling.series_elastic.value,
                    "vcm_zero_m": coupling.zero_m, "f_max_pps": coupling.f_max_pps,
                    **config.model_dump(mode="json")}


def plant_for(coupling: CouplingParams) -> PlantConfig:
    """The simulated rig's plant as the loop's coupling expects it: the tendon where the
    coupling puts it, the same VCM zero, a stimulator link sized for the top pulse rate."""
    return PlantConfig(series_elastic=coupling.series_elastic.value, vcm_zero_m=coupling.zero_m,
                       f_max_pps=coupling.f_max_pps)


@dataclass(frozen=True)
class SimRigProcess:
    """A running ``hilctl rig-sim``: what it serves (its ready line) and its rest channel."""

    proc: subprocess.Popen[str]
    ready: dict
    seed: int
    faults: str
    transport: Transport

    def rest(self, duration_s: float) -> None:
        """Let the simulated preparation rest ``duration_s`` more than its clock has run, and
        wait until it has (:mod:`hilctl.drivers.sim.rest_channel`)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None  # both piped
        try:
            self.proc.stdin.write(rest_request(duration_s).decode())
            self.proc.stdin.flush()
        except OSError as exc:
            raise UserError(f"rig-sim: cannot send it the rest ({exc})") from None
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            if not sel.select(_READY_TIMEOUT_S):
                raise UserError(f"rig-sim: no answer to a rest within {_READY_TIMEOUT_S:g} s")
        line = self.proc.stdout.readline()
        if RESTED_KEY not in line:
            raise UserError(f"rig-sim: exited during a rest (status {self.proc.poll()})")


@contextlib.contextmanager
def sim_rig_process(coupling: CouplingParams, seed: int = 0, faults: str = "",
                    keep_cpu_awake: bool = False, transport: Transport = DEFAULT_SIM_TRANSPORT
                    ) -> Iterator[SimRigProcess]:
    """Start ``hilctl rig-sim`` (its rests on its stdin), yield it ready, stop it with
    SIGTERM."""
    cmd = python_argv("hilctl.cli", "rig-sim", "--seed", str(seed), "--transport", transport,
                      "--plant-json", plant_for(coupling).model_dump_json(), "--rests-on-stdin")
    if faults:
        cmd += ["--faults", faults]
    if keep_cpu_awake:
        cmd.append("--keep-cpu-awake")
    # a session of its own: a terminal's Ctrl-C is for the loop, which ends the trial; rig-sim
    # ends with it (die_with_parent), its port never closed under the loop's last ticks
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=child_env(),
                            start_new_session=True)
    try:
        yield SimRigProcess(proc, _ready_line(proc), seed, faults, transport)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):  # stdin's flush: rig-sim may be gone
                    stream.close()


def _ready_line(proc: subprocess.Popen[str]) -> dict:
    assert proc.stdout is not None and proc.stderr is not None  # both piped
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(_READY_TIMEOUT_S):
            raise UserError(f"rig-sim: no ready line within {_READY_TIMEOUT_S:g} s")
    line = proc.stdout.readline()
    if not line:
        proc.wait()
        raise UserError(f"rig-sim exited with status {proc.returncode}: "
                        f"{proc.stderr.read().strip()}")
    return json.loads(line)


def lockstep_rig(coupling: CouplingParams, seed: int = 0, faults: FaultSpec | None = None,
                 rig_cls: type[LockstepRig] = LockstepRig) -> tuple[LockstepRig, dict]:
    """The rig emulator in this process, one rig tick per loop tick (run the loop on a
    :class:`~hilctl.runtime.rt.VirtualClock`), its plant matching ``coupling``, its CAN frames
    on the copy-free in-process bus (``HILCTL_LOCKSTEP_BUS``); and its description."""
    plant = plant_for(coupling)
    # in-process the serial link has no real baud rate: size it for the pulse rate
    rig = rig_cls(lockstep_rig_class()(seed, faults, plant), stimulator={
        "max_pulse_rate_pps": coupling.f_max_pps, "baudrate": 2_000_000,
        "amplitude_mv": round(coupling.stimulation.amplitude_v * 1e3)})
    return rig, {"kind": "lockstep", "seed": seed, **plant.model_dump(mode="json")}


class LockstepRing:
    """A recorder the lock-step loop may wait on: with no real time to keep, a full ring means
    "let the recorder catch up", not "the recorder fell behind" — while the recorder lives."""

    def __init__(self, link: RecorderLink) -> None:
        self._link, self._ring = link, link.ring
        self.push_params, self.push_event = link.push_params, link.push_event
        self.push_end, self.push_last_tick = link.push_end, link.push_last_tick
        self.reader_gone = link.reader_gone

    @property
    def drops(self) -> int:
        return self._ring.drops

    def push_tick(self, values: tuple) -> bool:
        while self._ring.backlog >= self._ring.tick_capacity and self.reader_gone() is None:
            time.sleep(0.001)  # the recorder is another process: nothing to wake on here
        return self._ring.push_tick(values)
