"""``hilctl canopen scan|info NODE|bringup --rig FILE``: bring up a bench by hand.

``scan`` lists the nodes that answer on the rig file's bus (an SDO read of the device type 0x1000
sent to every node id, and any heartbeat, PDO or EMCY heard meanwhile), each with its device
type and whether the rig file names it; ``info`` shows one node's identity 0x1018, device type,
name, NMT state (from its heartbeat) and, for the drive, its CiA 402 state. Neither writes to
any node. ``bringup`` runs the rig's whole bring-up (the drive enabled where it stands) and its
shutdown, and prints every step: node, object, answer.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hilctl.drivers.can.devices import open_bus
from hilctl.drivers.canopen.bringup import log as step_log
from hilctl.drivers.canopen.cia402 import state_of
from hilctl.drivers.canopen.rig import CanopenRig
from hilctl.drivers.config import RigConfig, load_rig_config
from hilctl.drivers.rig import open_rig
from hilctl.errors import UserError

#: Profiles a device type's low 16 bits name (CiA 301 0x1000).
_PROFILES = {301: "CiA 301 (no profile)", 401: "CiA 401 I/O", 402: "CiA 402 drive",
             404: "CiA 404 measuring device"}
_IDENTITY = (("vendor-ID", 1), ("product code", 2), ("revision number", 3),
             ("serial number", 4))


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("List the CANopen nodes on a rig's bus, or show one node's identity and "
                     "state, without writing to any node; or run the rig's bring-up and "
                     "shutdown once, printing every step: bringing up a bench by hand.")
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    scan = sub.add_parser("scan", help="the nodes answering on the bus")
    info = sub.add_parser("info", help="one node's identity, device type and state")
    info.add_argument("node", metavar="NODE", help="a node's name in the rig file, or its id")
    bringup = sub.add_parser("bringup", help="bring the rig up and shut it down, printing "
                                             "every step (enables the drive where it stands)")
    for q in (scan, info, bringup):
        q.add_argument("--rig", required=True, type=Path, metavar="FILE",
                       help="rig file of kind canopen (its [can] bus and [canopen.nodes])")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    config = load_rig_config(args.rig)
    if config.canopen is None:
        raise UserError(f"--rig {str(args.rig)!r}: rig.kind = {config.rig.kind!r}; allowed a "
                        "rig file of kind canopen")
    if args.action == "bringup":
        return _bringup(config)
    network = canopen.Network(open_bus(config.can))
    network.NOTIFIER_CYCLE = 0.02
    network.connect()
    try:
        lines = _scan(network, config) if args.action == "scan" else _info(network, config,
                                                                            args.node)
    finally:
        network.disconnect()
    print("\n".join(lines))
    return 0


def _bringup(config: RigConfig) -> int:
    """Configure, enable, shut down; every step printed, those before a failure too (the
    answer, on stdout: the steps' log lines are for a trial's terminal, not repeated here)."""
    rig = open_rig(config)
    assert isinstance(rig, CanopenRig)
    level = step_log.level
    step_log.setLevel(logging.WARNING)
    try:
        rig.configure()
        rig.activate()
    finally:
        rig.close()
        step_log.setLevel(level)
        print("\n".join(map(str, rig.bringup)))
    return 0


def _names(config: RigConfig) -> dict[int, str]:
    assert config.canopen is not None
    return {node.node_id: name for name, node in config.canopen.nodes.items()}


def _timeout_s(config: RigConfig) -> float:
    assert config.canopen is not None
    return config.canopen.sdo_timeout_s


def _bus(config: RigConfig) -> str:
    return f"{config.can.channel} ({config.can.interface}, {config.can.bitrate} bit/s)"


def _scan(network: canopen.Network, config: RigConfig) -> list[str]:
    network.scanner.search()
    time.sleep(_timeout_s(config))  # the answers of every node: a scan listens this long
    found = sorted(network.scanner.nodes)
    names = _names(config)
    if not found:
        raise UserError(f"no CANopen node answered on {_bus(config)} within "
                        f"{_timeout_s(config):g} s: check the bus power and its 120 Ω "
                        "terminations, that every node runs at this bit rate, and their ids")
    lines = [f"{len(found)} node(s) on {_bus(config)}:"]
    for node_id in found:
        name = names.get(node_id)
        named = f"{name} in the rig file" if name else "not in the rig file"
        lines.append(f"  node {node_id:3d}: {_device_type(network, node_id, config)}; {named}")
    for node_id, name in sorted(names.items()):
        if node_id not in found:
            lines.append(f"  node {node_id:3d}: {name} in the rig file, no answer")
    return lines


def _device_type(network: canopen.Network, node_id: int, config: RigConfig) -> str:
    try:
        return _type_words(_upload_u32(network, node_id, 0x1000, 0, config))
    except UserError as exc:
        return str(exc)


def _type_words(value: int) -> str:
    profile = value & 0xFFFF
    return (f"device type 0x{value:08X} "
            f"({_PROFILES.get(profile, f'profile {profile}')})")


def _sdo(network: canopen.Network, node_id: int, config: RigConfig) -> canopen.sdo.SdoClient:
    client = canopen.sdo.SdoClient(0x600 + node_id, 0x580 + node_id,
                                   canopen.ObjectDictionary())
    client.network = network
    client.RESPONSE_TIMEOUT = _timeout_s(config)
    network.subscribe(0x580 + node_id, client.on_response)
    return client


def _upload(network: canopen.Network, node_id: int, index: int, sub: int,
            config: RigConfig) -> bytes:
    client = _sdo(network, node_id, config)
    try:
        return client.upload(index, sub)
    except SdoAbortedError as exc:
        raise UserError(f"0x{index:04X}:{sub:02X}: SDO abort {exc}") from None
    except SdoCommunicationError:
        raise UserError(f"0x{index:04X}:{sub:02X}: no SDO answer from node {node_id} within "
                        f"{_timeout_s(config):g} s") from None
    finally:
        network.unsubscribe(0x580 + node_id, client.on_response)


def _upload_u32(network: canopen.Network, node_id: int, index: int, sub: int,
                config: RigConfig) -> int:
    return int.from_bytes(_upload(network, node_id, index, sub, config)[:4], "little")


def _info(network: canopen.Network, config: RigConfig, node: str) -> list[str]:
    names = _names(config)
    by_name = {name: node_id for node_id, name in names.items()}
    if node in by_name:
        node_id = by_name[node]
    elif node.isdigit() and 1 <= int(node) <= 127:
        node_id = int(node)
    else:
        raise UserError(f"NODE = {node!r}: neither a node of the rig file ("
                        f"{', '.join(by_name)}) nor a node id in [1, 127]")
    name = names.get(node_id, "not in the rig file")
    try:
        device_type = _upload_u32(network, node_id, 0x1000, 0, config)
    except UserError as exc:
        raise UserError(f"node {node_id} ({name}) on {_bus(config)}: {exc}: is it powered, "
                        "at this bit rate, with this id?") from None
    lines = [f"node {node_id} ({name}) on {_bus(config)}:", f"  {_type_words(device_type)}"]
    for label, sub in _IDENTITY:
        try:
            lines.append(f"  {label}: 0x{_upload_u32(network, node_id, 0x1018, sub, config):08X}")
        except UserError as exc:
            lines.append(f"  {label}: {exc}")
    try:
        text = _upload(network, node_id, 0x1008, 0, config).decode("latin-1").rstrip("\0")
        lines.append(f"  device name: {text}")
    except UserError:
        pass  # 0x1008 is optional
    lines.append(f"  NMT state: {_nmt_state(network, node_id, config)}")
    assert config.canopen is not None
    if node_id == config.canopen.nodes[config.canopen.signals.target.node].node_id:
        word = int.from_bytes(_upload(network, node_id, 0x6041, 0, config)[:2], "little")
        state = state_of(word)
        lines.append(f"  CiA 402 state: {state.value if state else 'undefined'} "
                     f"(statusword 0x{word:04X})")
    return lines


def _nmt_state(network: canopen.Network, node_id: int, config: RigConfig) -> str:
    assert config.canopen is not None
    nmt = canopen.nmt.NmtMaster(node_id)
    nmt.network = network
    network.subscribe(0x700 + node_id, nmt.on_heartbeat)
    try:
        return nmt.wait_for_heartbeat(config.canopen.heartbeat_timeout_ms / 1000.0).lower()
    except canopen.nmt.NmtError:
        return (f"unknown (no heartbeat within {config.canopen.heartbeat_timeout_ms} ms; its "
                "producer time 0x1017 may be 0)")
    finally:
        network.unsubscribe(0x700 + node_id, nmt.on_heartbeat)
