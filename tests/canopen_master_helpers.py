"""In-process CANopen devices for the master's tests: ``canopen.LocalNode`` slaves built from
the example's EDS files on a python-can virtual bus, with a minimal CiA 402 power state machine
and a SYNC responder written here (not hilctl's, not the simulated rig's): they apply the RPDOs
and answer each SYNC with the TPDOs as the master mapped them in their object dictionaries, and
send their heartbeat every 200 SYNCs (in SYNC time, as the lock-step rig's do)."""

from __future__ import annotations

import itertools
import struct
import threading
from pathlib import Path

import can
import canopen

from hilctl.drivers.canopen.bringup import Master
from hilctl.drivers.canopen.cia402 import State
from hilctl.drivers.canopen.rig import CanopenRig
from hilctl.drivers.config import load_rig_config, rig_config
from hilctl.drivers.rig import RigSample

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "bench-canopen.toml"
_channels = itertools.count()
#: An I/O module with its channels at manufacturer-specific indices, and where they are.
VENDOR_IO_EDS = ROOT / "tests" / "data" / "vendor-io.eds"
VENDOR_IO_OBJECTS = {"force": "0x2100:01", "trigger": "0x2200:01", "amplitude": "0x2110:01"}


def next_channel(prefix: str = "canopen") -> str:
    return f"{prefix}-{next(_channels)}"


#: statusword of each state, as a drive reports it (bits 0-3, 5, 6; voltage enabled, bit 4)
STATUSWORDS = {State.NOT_READY_TO_SWITCH_ON: 0x0000, State.SWITCH_ON_DISABLED: 0x0240,
               State.READY_TO_SWITCH_ON: 0x0231, State.SWITCHED_ON: 0x0233,
               State.OPERATION_ENABLED: 0x0237, State.QUICK_STOP_ACTIVE: 0x0217,
               State.FAULT_REACTION_ACTIVE: 0x021F, State.FAULT: 0x0218}


class Drive:
    """A LocalNode drive whose controlword writes move a CiA 402 power state machine."""

    def __init__(self, node: canopen.LocalNode, start: State = State.SWITCH_ON_DISABLED,
                 refuse_enable: bool = False) -> None:
        self.node, self.refuse_enable = node, refuse_enable
        self.states = [start]
        self._set(start)
        self._controlword = 0
        self.controlwords: list[int] = []  # every controlword written, by SDO or RPDO
        node.add_write_callback(self._on_write)

    @property
    def state(self) -> State:
        return self.states[-1]

    def _set(self, state: State) -> None:
        if state is not self.states[-1]:
            self.states.append(state)
        self.node.set_data(0x6041, 0, struct.pack("<H", STATUSWORDS[state]))

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == 0x6060:
            self.node.set_data(0x6061, 0, data)
        if index != 0x6040:
            return
        word = struct.unpack("<H", data)[0]
        self.controlwords.append(word)
        rising_reset = word & 0x80 and not self._controlword & 0x80
        self._controlword = word
        state = self.state
        if state is State.FAULT:
            if rising_reset:
                self._set(State.SWITCH_ON_DISABLED)
        elif word & 0x02 == 0:
            self._set(State.SWITCH_ON_DISABLED)  # disable voltage
        elif word & 0x04 == 0:
            if state is State.OPERATION_ENABLED:  # quick stop, option code 2: then disabled
                self._set(State.QUICK_STOP_ACTIVE)
                self._set(State.SWITCH_ON_DISABLED)
            else:
                self._set(State.SWITCH_ON_DISABLED)
        elif word & 0x8F == 0x06 and state in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON,
                                               State.OPERATION_ENABLED):
            self._set(State.READY_TO_SWITCH_ON)
        elif word & 0x8F == 0x07 and state is State.READY_TO_SWITCH_ON:
            self._set(State.SWITCHED_ON)
        elif word & 0x8F == 0x0F and state is State.SWITCHED_ON and not self.refuse_enable:
            self._set(State.OPERATION_ENABLED)


def _boot_up_on_reset(node: canopen.LocalNode):
    """A device answers NMT reset with its boot-up message (the library's LocalNode only
    changes its state)."""
    def on_command(can_id: int, data: bytearray, timestamp: float) -> None:
        if data[0] in (0x81, 0x82) and data[1] in (0, node.id):
            node.nmt.send_command(data[0])
    return on_command


class Bench:
    """The example rig's two nodes as LocalNodes on a virtual bus (and hilctl's bring-up
    master on it, ``with_master``)."""

    def __init__(self, start: State = State.SWITCH_ON_DISABLED, refuse_enable: bool = False,
                 state_timeout_s: float = 1.0, with_master: bool = True,
                 vendor_io: bool = False) -> None:
        config = load_rig_config(EXAMPLE)
        assert config.canopen is not None
        canopen_section = config.canopen.model_dump()
        canopen_section["state_timeout_s"] = state_timeout_s
        if vendor_io:  # the I/O node a vendor's, its signals moved by the rig file alone
            canopen_section["nodes"]["io"]["eds"] = str(VENDOR_IO_EDS)
            for key, address in VENDOR_IO_OBJECTS.items():
                canopen_section["signals"][key]["object"] = address
        self.config = rig_config({**config.model_dump(), "canopen": canopen_section})
        self.plan = self.config.canopen_plan()
        self.channel = channel = next_channel()
        self.devices = canopen.Network()
        self.devices.connect(interface="virtual", channel=channel)
        self.drive_node = canopen.LocalNode(1, self.plan.node("drive").eds)
        self.io_node = canopen.LocalNode(2, self.plan.node("io").eds)
        for node in (self.drive_node, self.io_node):
            self.devices.add_node(node)
            self.devices.subscribe(0, _boot_up_on_reset(node))
        self.drive = Drive(self.drive_node, start, refuse_enable)
        self.syncs = SyncResponder(self.devices, (self.drive_node, self.io_node))
        self.bus: can.BusABC | None = None
        self.master: Master | None = None
        if with_master:
            self.bus = can.Bus(interface="virtual", channel=channel)
            assert self.config.canopen is not None
            self.master = Master(self.bus, self.plan, self.config.canopen, 1.0 / 2000)
            self.master.attach()

    def close(self) -> None:
        if self.master is not None:
            self.master.detach()
        if self.bus is not None:
            self.bus.shutdown()
        self.devices.disconnect()


class SyncResponder:
    """RPDOs latched, and at each SYNC applied and answered with the mapped TPDOs; the drive's
    position follows its target; a heartbeat every 200 SYNCs. ``answered`` counts the SYNCs
    answered (a test waits on it, never on time)."""

    HEARTBEAT_EVERY = 200

    def __init__(self, network: canopen.Network, nodes: tuple[canopen.LocalNode, ...]) -> None:
        self.network, self.nodes = network, nodes
        self.latched: dict[int, bytes] = {}
        self.answered = 0
        self.cond = threading.Condition()
        self.tpdos_on = True
        self.heartbeat_on = True
        self.emcy: tuple[int, bytes] | None = None  # (node id, payload) sent with an answer
        for node in nodes:
            for n in range(4):
                network.subscribe(0x200 + 0x100 * n + node.id, self._on_rpdo)
        network.subscribe(0x080, self._on_sync)

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.latched[can_id] = bytes(data)

    def _mapping(self, node: canopen.LocalNode, index: int) -> list[tuple[int, int, int]]:
        count = node.sdo[index][0].raw
        return [((v := node.sdo[index][k].raw) >> 16, (v >> 8) & 0xFF, (v & 0xFF) // 8)
                for k in range(1, count + 1)]

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for node in self.nodes:
            if node.nmt.state != "OPERATIONAL":
                continue
            for n in range(4):
                cob = node.sdo[0x1400 + n][1].raw
                if cob & 1 << 31 or cob not in self.latched:
                    continue
                payload, offset = self.latched[cob], 0
                for index, sub, size in self._mapping(node, 0x1600 + n):
                    node.set_data(index, sub, payload[offset:offset + size])
                    offset += size
            if 0x6064 in node.object_dictionary:
                node.set_data(0x6064, 0, node.get_data(0x607A, 0))
            for n in range(4):
                cob = node.sdo[0x1800 + n][1].raw
                if cob & 1 << 31:
                    continue
                payload = b"".join(node.get_data(i, s) for i, s, _ in
                                   self._mapping(node, 0x1A00 + n))
                if self.tpdos_on:
                    self.network.send_message(cob, payload)
            if self.heartbeat_on and self.answered % self.HEARTBEAT_EVERY == 0:
                self.network.send_message(0x700 + node.id, bytes([0x05]))
        if self.emcy is not None:
            node_id, payload = self.emcy
            self.network.send_message(0x80 + node_id, payload)
            self.emcy = None
        with self.cond:
            self.answered += 1
            self.cond.notify_all()

    def wait_answered(self, count: int) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: self.answered >= count, timeout=5.0), \
                f"SYNC {count} not answered"




def emcy_payload(code: int, error_register: int = 0x01) -> bytes:
    """An EMCY's 8 bytes (CiA 301): error code, error register, 5 manufacturer bytes."""
    return struct.pack("<HB5x", code, error_register)


class AnsweredRig(CanopenRig):
    """The master's rig on a bench whose devices answer in their own thread: each write waits
    until its SYNC is answered (on a condition, never a sleep), so the next read has the TPDOs
    whatever the machine's load, as on a bus whose devices answer within the tick."""

    bench: Bench

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        super().write(setpoint_um, enable, pulse, amplitude_mv)
        self.bench.syncs.wait_answered(self.syncs)


def answered_rig(bench: Bench) -> AnsweredRig:
    """An AnsweredRig on ``bench``'s bus, not yet configured."""
    config = bench.config.model_dump()
    config["can"] = {"interface": "virtual", "channel": bench.channel}
    rig = AnsweredRig(rig_config(config))
    rig.bench = bench
    return rig


class Trial:
    """An AnsweredRig configured and active on ``bench``; ``tick`` runs one loop tick."""

    def __init__(self, bench: Bench) -> None:
        self.bench = bench
        self.rig = answered_rig(bench)
        self.rig.configure()
        self.rig.activate()

    def heartbeats_in_sync_time(self) -> None:
        """Only the responder's heartbeats from here on (every 200 SYNCs), none of the
        library's own in real time."""
        for node in (self.bench.drive_node, self.bench.io_node):
            node.nmt.stop_heartbeat()

    def tick(self, setpoint_um: float = 0.0, pulse: bool = False,
             amplitude_mv: int | None = None) -> RigSample:
        sample = self.rig.read()
        self.rig.write(setpoint_um, True, pulse, amplitude_mv)
        return sample

    def until_fault(self, ticks: int) -> RigSample:
        for _ in range(ticks):
            sample = self.tick()
            if sample.faults:
                return sample
        raise AssertionError(f"no fault in {ticks} ticks")

    def close(self) -> None:
        self.rig.close()
        self.bench.close()
