"""What a CANopen rig file means on the bus: the nodes' dictionaries, the PDOs, the budget.

The PDO layout follows from the signals, by one rule the master writes by SDO at bring-up:

- the drive (the node of ``target``) receives RPDO 1 (the target and any other output of the
  drive's), sent every tick, and RPDO 2 (the controlword), sent when it changes;
- every other node receives RPDO 1 (its outputs: trigger, amplitude), sent when it changes: the
  trigger is high for one tick per pulse and the amplitude changes only with a pulse;
- every node sends TPDO 1 at every SYNC (transmission type 1): the drive's statusword first,
  then the node's inputs (position, force) in the order of the file's signals.

Each is checked here against the node's EDS, with every problem of the file in one list: an
object the EDS lacks (or cannot map, or maps the other way), a PDO over 8 bytes, a drive
without cyclic synchronous position, a bus budget over 70 % at the configured bit rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from canopen.objectdictionary import ObjectDictionary

from hilctl.drivers.can.budget import MAX_BUS_LOAD, frame_bits_worst_case
from hilctl.drivers.canopen import objects as o
from hilctl.drivers.canopen.budget import Budget, BudgetLine, frame_bits_exact
from hilctl.drivers.canopen.config import CanopenConfig, Signal
from hilctl.drivers.canopen.eds import default_int, find, load_eds, mappable_problem
from hilctl.virtual_env.servo import ServoParams

#: The signals the master writes (RPDOs); the others it reads (TPDOs).
OUTPUT_SIGNALS = ("target", "trigger", "amplitude")
#: A classic CAN frame's data field.
MAX_PDO_BYTES = 8
#: NMT state byte of a heartbeat in *operational*.
_OPERATIONAL = 0x05


@dataclass(frozen=True, slots=True)
class Mapped:
    """One object in a PDO: which signal (or ``controlword``/``statusword``), where, how."""

    key: str
    address: o.Address
    fmt: str
    bits: int

    @property
    def mapping_value(self) -> int:
        """The entry of the PDO mapping parameter: index, sub-index, length in bits."""
        return self.address.index << 16 | self.address.subindex << 8 | self.bits


@dataclass(frozen=True, slots=True)
class Pdo:
    node: str
    node_id: int
    receive: bool  # an RPDO: the node receives it
    number: int  # 1 to 4
    entries: tuple[Mapped, ...]
    every_tick: bool  # else sent when its content changes (RPDOs only)

    @property
    def name(self) -> str:
        return f"{'RPDO' if self.receive else 'TPDO'} {self.number}"

    @property
    def cob_id(self) -> int:
        base = o.RPDO_BASE if self.receive else o.TPDO_BASE
        return base + 0x100 * (self.number - 1) + self.node_id

    @property
    def comm_index(self) -> int:
        return (o.RPDO_COMM if self.receive else o.TPDO_COMM) + self.number - 1

    @property
    def map_index(self) -> int:
        return (o.RPDO_MAP if self.receive else o.TPDO_MAP) + self.number - 1

    @property
    def length(self) -> int:
        return sum(e.bits for e in self.entries) // 8

    @property
    def struct_format(self) -> str:
        return "<" + "".join(e.fmt for e in self.entries)

    def index_of(self, key: str) -> int | None:
        return next((i for i, e in enumerate(self.entries) if e.key == key), None)


@dataclass(frozen=True, slots=True)
class Node:
    name: str
    node_id: int
    eds: str
    od: ObjectDictionary = field(compare=False, repr=False)


@dataclass(frozen=True, slots=True)
class CanopenPlan:
    nodes: tuple[Node, ...]
    drive: Node
    pdos: tuple[Pdo, ...]
    budget: Budget
    following_error_counts: int

    def node(self, name: str) -> Node:
        return next(n for n in self.nodes if n.name == name)

    def pdos_of(self, node: str) -> tuple[Pdo, ...]:
        return tuple(p for p in self.pdos if p.node == node)


class PlanError(ValueError):
    """Every problem of a CANopen rig file, one line each."""


def following_error_window_um(config: CanopenConfig, max_lag_ticks: int, tick_s: float) -> float:
    """The drive's following-error window: the file's, or the distance the VCM's slew limit lets
    the command run ahead of the position during the rig's lag budget (``timing.max_lag_ticks``):
    a drive further behind than that is not following."""
    if config.following_error_um is not None:
        return config.following_error_um
    return ServoParams().slew_m_per_s * max_lag_ticks * tick_s * 1e6


def build_plan(config: CanopenConfig, *, loop_hz: float, bitrate: int,
               max_pulse_rate_pps: float, max_lag_ticks: int, where: str = "") -> CanopenPlan:
    """The plan of ``config``, or PlanError listing every problem; ``where`` (the rig file)
    ends each line."""
    problems: list[str] = []
    suffix = f" ({where})" if where else ""

    def refuse(key: str, value: object, why: str) -> None:
        problems.append(f"{key} = {value!r}: {why}{suffix}")

    nodes: dict[str, Node] = {}
    for name, node in config.nodes.items():
        try:
            nodes[name] = Node(name, node.node_id, node.eds, load_eds(node.eds, node.node_id))
        except ValueError as exc:
            refuse(f"canopen.nodes.{name}.eds", node.eds, str(exc))
    drive_name = config.signals.target.node
    entries: dict[tuple[str, bool], list[Mapped]] = {}
    if drive_name in nodes:
        _check_drive(nodes[drive_name], refuse)
        od = nodes[drive_name].od
        for key, address, writes in (("controlword", o.CONTROLWORD, True),
                                     ("statusword", o.STATUSWORD, False)):
            mapped = _mapped(od, key, address, writes)
            if isinstance(mapped, str):
                refuse(f"canopen.nodes.{drive_name}.eds", nodes[drive_name].eds,
                       f"the drive's {key}: {mapped}")
            elif writes:
                entries[(f"{drive_name}:control", True)] = [mapped]
            else:
                entries[(drive_name, False)] = [mapped]
    used: dict[tuple[str, o.Address], str] = {}
    for key, signal in config.signal_items():
        if signal.node not in nodes:
            continue
        writes = key in OUTPUT_SIGNALS
        mapped = _signal_mapped(nodes[signal.node].od, key, signal, writes)
        if isinstance(mapped, str):
            refuse(f"canopen.signals.{key}.object", signal.object, f"{mapped} of node "
                   f"{signal.node} ({nodes[signal.node].eds})")
            continue
        other = used.setdefault((signal.node, mapped.address), key)
        if other != key:
            refuse(f"canopen.signals.{key}.object", signal.object,
                   f"also canopen.signals.{other}'s; a signal needs an object of its own")
            continue
        group = entries.setdefault((signal.node, writes), [])
        if sum(e.bits for e in group) + mapped.bits > 8 * MAX_PDO_BYTES:
            listed = " + ".join(f"{e.address} ({e.bits} bits)" for e in [*group, mapped])
            refuse(f"canopen.signals.{key}.object", signal.object,
                   f"node {signal.node}'s {'RPDO' if writes else 'TPDO'} 1 would carry "
                   f"{listed}, {sum(e.bits for e in [*group, mapped]) // 8} bytes; a PDO "
                   f"carries at most {MAX_PDO_BYTES} (put the signal on another node)")
            continue
        group.append(mapped)
    pdos = _pdos(nodes, drive_name, entries)
    for pdo in pdos:
        missing = _missing_pdo_objects(nodes[pdo.node].od, pdo)
        if missing:
            refuse(f"canopen.nodes.{pdo.node}.eds", nodes[pdo.node].eds,
                   f"{pdo.name} needs {', '.join(map(str, missing))}, which the EDS lacks")
    for loaded in nodes.values():
        for address in (o.PRODUCER_HEARTBEAT, o.CONSUMER_HEARTBEAT):
            if find(loaded.od, address) is None:
                refuse(f"canopen.nodes.{loaded.name}.eds", loaded.eds,
                       f"no heartbeat object {address} in the EDS")
    budget = _budget(config, pdos, loop_hz, bitrate, max_pulse_rate_pps)
    if budget.load > MAX_BUS_LOAD:
        refuse("can.bitrate", bitrate,
               f"the CANopen traffic at timing.loop_hz = {loop_hz:g} is "
               f"{budget.bits_per_tick:.1f} bits per tick ({budget.describe()}), "
               f"{budget.load:.1%} of the bus; the limit is {MAX_BUS_LOAD:.0%} (fewer or "
               "shorter PDOs, or a lower loop rate)")
    if problems:
        raise PlanError("\n".join(problems))
    window_um = following_error_window_um(config, max_lag_ticks, 1.0 / loop_hz)
    counts = max(1, round(window_um * 1e-6 / config.signals.position.m_per_count))
    return CanopenPlan(tuple(nodes.values()), nodes[drive_name], pdos, budget, counts)


#: Adds one problem: (key, value, why).
Refuse = Callable[[str, object, str], None]


def _check_drive(node: Node, refuse: Refuse) -> None:
    key = f"canopen.nodes.{node.name}.eds"
    for address in (o.MODES_OF_OPERATION, o.MODES_OF_OPERATION_DISPLAY, o.FOLLOWING_ERROR_WINDOW,
                    o.INTERPOLATION_PERIOD_VALUE, o.INTERPOLATION_PERIOD_INDEX):
        if find(node.od, address) is None:
            refuse(key, node.eds, f"the drive (the node of canopen.signals.target) has no "
                                  f"{address}, which CiA 402 cyclic synchronous position needs")
    modes = default_int(find(node.od, o.SUPPORTED_DRIVE_MODES))
    if modes is None:
        refuse(key, node.eds, f"the drive gives no supported drive modes "
                              f"({o.SUPPORTED_DRIVE_MODES}); hilctl needs mode 8, cyclic "
                              "synchronous position (bit 7)")
    elif not modes & o.CSP_SUPPORTED_BIT:
        refuse(key, node.eds, f"the drive's supported drive modes {o.SUPPORTED_DRIVE_MODES} = "
                              f"0x{modes:08X} lack mode 8, cyclic synchronous position (bit 7)")


def _mapped(od: ObjectDictionary, key: str, address: o.Address, writes: bool) -> Mapped | str:
    var = find(od, address)
    problem = mappable_problem(var, address, writes)
    if problem is not None or var is None or var.data_type is None:
        return problem or ""
    fmt, bits = o.PDO_TYPES[var.data_type]
    return Mapped(key, address, fmt, bits)


def _signal_mapped(od: ObjectDictionary, key: str, signal: Signal, writes: bool) -> Mapped | str:
    mapped = _mapped(od, key, o.parse_address(signal.object), writes)
    bit = getattr(signal, "bit", None)
    if isinstance(mapped, Mapped) and bit is not None and bit >= mapped.bits:
        return f"bit {bit} is outside {mapped.address}'s {mapped.bits} bits"
    return mapped


def _pdos(nodes: dict[str, Node], drive: str, entries: dict[tuple[str, bool], list[Mapped]]
          ) -> tuple[Pdo, ...]:
    pdos = []
    for name, node in nodes.items():
        outputs = entries.get((name, True))
        if outputs:
            pdos.append(Pdo(name, node.node_id, True, 1, tuple(outputs),
                            every_tick=name == drive))
        control = entries.get((f"{name}:control", True))
        if control:
            pdos.append(Pdo(name, node.node_id, True, 2, tuple(control), every_tick=False))
        inputs = entries.get((name, False))
        if inputs:
            pdos.append(Pdo(name, node.node_id, False, 1, tuple(inputs), every_tick=True))
    return tuple(pdos)


def _missing_pdo_objects(od: ObjectDictionary, pdo: Pdo) -> list[o.Address]:
    wanted = [o.Address(pdo.comm_index, 1), o.Address(pdo.comm_index, 2),
              *(o.Address(pdo.map_index, s) for s in range(len(pdo.entries) + 1))]
    return [a for a in wanted if find(od, a) is None]


def _budget(config: CanopenConfig, pdos: tuple[Pdo, ...], loop_hz: float, bitrate: int,
            max_pulse_rate_pps: float) -> Budget:
    """SYNC and TPDOs every tick, the target's RPDO every tick, the trigger's when it changes
    (up and down once per pulse at the top rate), the controlword's not during a trial (it
    changes only when the state machine is walked); heartbeats at their period."""
    pulse_share = min(1.0, 2.0 * max_pulse_rate_pps / loop_hz)
    lines = [BudgetLine("SYNC", frame_bits_exact(o.SYNC_ID, b""), 1.0)]
    for pdo in pdos:
        share = (1.0 if pdo.every_tick else
                 0.0 if pdo.index_of("controlword") is not None else pulse_share)
        lines.append(BudgetLine(f"{pdo.node} {pdo.name}", frame_bits_worst_case(pdo.length),
                                share))
    heartbeat_share = 1000.0 / config.heartbeat_ms / loop_hz
    for node_id in (config.master_node_id, *(n.node_id for n in config.nodes.values())):
        lines.append(BudgetLine(f"heartbeat {node_id}", frame_bits_exact(
            o.HEARTBEAT_BASE + node_id, bytes([_OPERATIONAL])), heartbeat_share))
    return Budget(tuple(lines), loop_hz, bitrate)


def eds_path(eds: str, rig_dir: Path) -> str:
    """An EDS path of a rig file, resolved against the file's folder."""
    path = Path(eds).expanduser()
    return str(path if path.is_absolute() else (rig_dir / path).resolve())
