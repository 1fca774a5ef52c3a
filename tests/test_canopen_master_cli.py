"""``hilctl canopen scan|info|bringup`` against the in-process devices of
tests/canopen_master_helpers.py, and the clear error when nothing answers."""

from __future__ import annotations

import pytest
from canopen_master_helpers import EXAMPLE, Bench, next_channel

from hilctl.cli import main
from hilctl.drivers.canopen.cia402 import State


@pytest.fixture
def bench():
    b = Bench(with_master=False)
    yield b
    b.close()


def _rig_file(tmp_path, channel: str):
    text = EXAMPLE.read_text().replace('interface = "socketcan"', 'interface = "virtual"')
    text = text.replace('channel = "can0"', f'channel = "{channel}"')
    text = text.replace('eds = "eds/', f'eds = "{EXAMPLE.parent}/eds/')
    path = tmp_path / "bench.toml"
    path.write_text(text)
    return path


def test_scan_lists_the_nodes_that_answer(tmp_path, capsys, bench):
    path = _rig_file(tmp_path, bench.channel)
    assert main(["canopen", "scan", "--rig", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"2 node(s) on {bench.channel} (virtual, 1000000 bit/s):",
                   "  node   1: device type 0x00020192 (CiA 402 drive); drive in the rig file",
                   "  node   2: device type 0x000F0191 (CiA 401 I/O); io in the rig file"]


def test_info_shows_identity_and_state(tmp_path, capsys, bench):
    path = _rig_file(tmp_path, bench.channel)
    bench.drive_node.sdo[0x1017].raw = 50  # it produces heartbeats: the NMT state is known
    assert main(["canopen", "info", "drive", "--rig", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"node 1 (drive) on {bench.channel} (virtual, 1000000 bit/s):",
                   "  device type 0x00020192 (CiA 402 drive)",
                   "  vendor-ID: 0x00000000", "  product code: 0x00000402",
                   "  revision number: 0x00010000", "  serial number: 0x00000001",
                   "  device name: hilctl generic CiA 402 drive",
                   "  NMT state: pre-operational",
                   "  CiA 402 state: switch on disabled (statusword 0x0240)"]


def test_nothing_answering_is_a_clear_error(tmp_path, capsys):
    path = _rig_file(tmp_path, next_channel("empty"))
    assert main(["canopen", "scan", "--rig", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hilctl canopen: no CANopen node answered on empty-") and \
        "within 0.5 s: check the bus power" in err and "Traceback" not in err
    assert main(["canopen", "info", "7", "--rig", str(path)]) == 2
    err = capsys.readouterr().err
    assert "node 7 (not in the rig file)" in err and "no SDO answer from node 7" in err
    assert main(["canopen", "info", "pump", "--rig", str(path)]) == 2
    assert "NODE = 'pump': neither a node of the rig file (drive, io)" in capsys.readouterr().err


def test_bringup_prints_every_step_and_leaves_the_nodes_pre_operational(tmp_path, capsys, bench):
    path = _rig_file(tmp_path, bench.channel)
    assert main(["canopen", "bringup", "--rig", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "node 1 (drive) NMT: reset node → boot-up [ok]"
    assert "node 1 (drive) 0x6060:00: write 8 → read back 8 [ok]" in out
    assert "node 1 (drive) 0x6040:00: controlword enable operation → written [ok]" in out
    assert out[-1].startswith("node 2 (io) NMT: enter pre-operational → heartbeat state")
    assert bench.drive.states[-1].value == "switch on disabled"


def test_a_failed_bringup_prints_its_steps_and_exits_2(tmp_path, capsys, bench):
    bench.drive.refuse_enable = True
    path = _rig_file(tmp_path, bench.channel)
    text = path.read_text().replace("tpdo_timeout_ticks = 4", "tpdo_timeout_ticks = 4\n"
                                    "state_timeout_s = 0.2")
    path.write_text(text)
    assert main(["canopen", "bringup", "--rig", str(path)]) == 2
    captured = capsys.readouterr()
    assert "node 1 (drive) 0x6041:00: await operation enabled → 0x0233 (switched on) after " \
           "0.2 s [FAILED]" in captured.out.splitlines()
    assert captured.err.startswith("hilctl canopen: CANopen bring-up: node 1 (drive) 0x6041:00")
    # walked back from where it stopped: the drive disabled, the nodes never started
    assert bench.drive.states[-2:] == [State.SWITCHED_ON, State.SWITCH_ON_DISABLED]
    assert bench.drive_node.nmt.state == bench.io_node.nmt.state == "PRE-OPERATIONAL"
