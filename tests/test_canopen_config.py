"""A rig file of ``kind = "canopen"``: the example loads, and each kind of bad file is refused
with one line per problem naming the file, the key and the value."""

import re
import shutil
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hilctl.drivers.can.budget import frame_bits_worst_case
from hilctl.drivers.canopen.budget import frame_bits_exact
from hilctl.drivers.config import load_rig_config
from hilctl.drivers.interfaces import ConfigurationError
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.params import TICK_S

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "bench-canopen.toml"
EDS_DIR = ROOT / "docs" / "examples" / "eds"
VENDOR_EDS = ROOT / "tests" / "data" / "vendor-io.eds"


def _rig(tmp_path: Path, text: str | None = None, **replace: str) -> Path:
    """The example rig (or ``text``) beside copies of its EDS files, with lines replaced."""
    shutil.copytree(EDS_DIR, tmp_path / "eds", dirs_exist_ok=True)
    text = EXAMPLE.read_text() if text is None else text
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "bench.toml"
    path.write_text(text)
    return path


def _refusal(path: Path) -> list[str]:
    with pytest.raises(ConfigurationError) as info:
        load_rig_config(path)
    return str(info.value).splitlines()


def test_the_example_bench_loads_with_its_pdos_and_budget():
    config = load_rig_config(EXAMPLE)
    plan = config.canopen_plan()
    assert config.rig.kind == "canopen"
    assert plan.drive.name == "drive" and plan.drive.node_id == 1
    layout = {(p.node, p.name): (hex(p.cob_id), [str(e.address) for e in p.entries], p.every_tick)
              for p in plan.pdos}
    assert layout == {
        ("drive", "RPDO 1"): ("0x201", ["0x607A:00"], True),
        ("drive", "RPDO 2"): ("0x301", ["0x6040:00"], False),
        ("drive", "TPDO 1"): ("0x181", ["0x6041:00", "0x6064:00"], True),
        ("io", "RPDO 1"): ("0x202", ["0x6200:01", "0x6411:01"], False),
        ("io", "TPDO 1"): ("0x182", ["0x6401:01"], True),
    }
    # SYNC 51 (exact) + 95 + 115 + 75 every tick, the trigger's 85 bits 0.12 times a tick
    # (up and down at 120 pulses/s), three heartbeats at 10 Hz
    assert plan.budget.bits_per_tick == pytest.approx(51 + 95 + 115 + 75 + 85 * 0.12
                                                      + (59 + 58 + 58) / 200)
    assert config.bus_load == pytest.approx(0.694, abs=5e-4) and config.bus_load < 0.70


def test_eds_paths_are_relative_to_the_rig_file(tmp_path, monkeypatch):
    path = _rig(tmp_path)
    monkeypatch.chdir(ROOT)  # elsewhere than the file
    config = load_rig_config(path)
    assert config.canopen is not None
    assert config.canopen.nodes["drive"].eds == str(tmp_path / "eds" / "generic-cia402-drive.eds")


def test_the_following_error_window_follows_the_safety_limits_slew():
    plan = load_rig_config(EXAMPLE).canopen_plan()
    # the distance the command may run ahead in the lag budget (3 ticks) at the slew limit
    window_m = SafetyLimits().slew_m_per_s * 3 * TICK_S
    assert plan.following_error_counts == round(window_m / 1e-6)


def test_an_object_the_eds_lacks_is_named_with_the_file_key_and_value(tmp_path):
    path = _rig(tmp_path, **{'object = "0x6401:01"': 'object = "0x6402:01"'})
    (line,) = _refusal(path)
    assert line.startswith("canopen.signals.force.object = '0x6402:01': no object 0x6402:01 "
                           "in the EDS of node io ("), line
    assert "generic-cia401-io.eds" in line and line.endswith(f"({path})")


def test_a_read_only_object_for_an_output_is_refused(tmp_path):
    path = _rig(tmp_path, **{'object = "0x6411:01"': 'object = "0x6401:02"'})
    (line,) = _refusal(path)
    assert line.startswith("canopen.signals.amplitude.object = '0x6401:02': 0x6401:02 "
                           "(Analogue input 2) is read-only (ro)"), line


def test_a_pdo_over_8_bytes_is_refused(tmp_path):
    # the following error actual value as the force does not fit beside statusword and position
    path = _rig(tmp_path, **{'node = "io"\nobject = "0x6401:01"':
                             'node = "drive"\nobject = "0x60F4:00"'})
    lines = _refusal(path)
    assert lines[0].startswith("canopen.signals.force.object = '0x60F4:00': node drive's TPDO 1 "
                               "would carry 0x6041:00 (16 bits) + 0x6064:00 (32 bits) + "
                               "0x60F4:00 (32 bits), 10 bytes; a PDO carries at most 8"), lines


def test_a_bus_budget_over_70_percent_states_the_bits_per_tick(tmp_path):
    path = _rig(tmp_path, **{"bitrate = 1000000": "bitrate = 500000"})
    (line,) = _refusal(path)
    assert line.startswith("can.bitrate = 500000: the CANopen traffic at timing.loop_hz = 2000 "
                           "is 347.1 bits per tick (SYNC 51 + drive RPDO 1 95 + drive TPDO 1 "
                           "115 + io RPDO 1 85×0.12 + io TPDO 1 75 + heartbeat"), line
    assert "138.8% of the bus; the limit is 70%" in line


def test_a_drive_without_cyclic_synchronous_position_is_refused(tmp_path):
    path = _rig(tmp_path)
    eds = tmp_path / "eds" / "generic-cia402-drive.eds"
    text = eds.read_text()
    section = re.search(r"\[6502\][^\[]*", text)
    assert section is not None
    eds.write_text(text.replace(section[0], section[0].replace("0x000003A1", "0x00000321")))
    (line,) = _refusal(path)
    assert line.startswith(f"canopen.nodes.drive.eds = '{eds}': the drive's supported drive "
                           "modes 0x6502:00 = 0x00000321 lack mode 8, cyclic synchronous "
                           "position (bit 7)"), line


def test_every_problem_of_a_file_is_one_line(tmp_path):
    path = _rig(tmp_path, **{'object = "0x6401:01"': 'object = "0x6499:01"',
                             'object = "0x6200:01"': 'object = "0x6299:01"',
                             'eds = "eds/generic-cia402-drive.eds"': 'eds = "eds/missing.eds"'})
    lines = _refusal(path)
    assert [line.split(" = ")[0] for line in lines] == [
        "canopen.nodes.drive.eds", "canopen.signals.force.object",
        "canopen.signals.trigger.object"], lines
    assert "no such file" in lines[0]


@pytest.mark.parametrize(("old", "new", "start"), [
    ('kind = "canopen"', 'kind = "ethercat"', "rig.kind = 'ethercat': Input should be"),
    ('node = "io"\nobject = "0x6200:01"', 'node = "stim"\nobject = "0x6200:01"',
     "canopen.signals.trigger.node = 'stim': no such node; allowed one of drive, io"),
    ("node_id = 2", "node_id = 1", "canopen.nodes.io.node_id = 1: also node drive's"),
    ('object = "0x6200:01"', 'object = "6200:01"', "canopen.signals.trigger.object = '6200:01'"),
    ("bit = 0", "bit = 9", "canopen.signals.trigger.object = '0x6200:01': bit 9 is outside "
                           "0x6200:01's 8 bits"),
])
def test_bad_values_are_refused_by_name(tmp_path, old, new, start):
    lines = _refusal(_rig(tmp_path, **{old: new}))
    assert lines[0].startswith(start), lines


def test_a_canopen_rig_needs_its_tables_and_only_it_has_them(tmp_path):
    bare = tmp_path / "bare.toml"
    bare.write_text('[rig]\nkind = "canopen"\n')
    assert _refusal(bare)[0].startswith("rig.kind = 'canopen': needs the [canopen] tables")
    other = _rig(tmp_path, **{'kind = "canopen"': 'kind = "hilrig"'})
    assert _refusal(other)[0].startswith("rig.kind = 'hilrig': the [canopen] tables are for "
                                         "rig.kind = 'canopen'")


def test_a_vendor_eds_with_other_indices_works_by_editing_the_rig_file_alone(tmp_path):
    shutil.copy(VENDOR_EDS, tmp_path / "vendor-io.eds")
    path = _rig(tmp_path, **{'eds = "eds/generic-cia401-io.eds"': 'eds = "vendor-io.eds"'})
    assert _refusal(path)[0].startswith("canopen.signals.force.object = '0x6401:01': no object")
    path = _rig(tmp_path, EXAMPLE.read_text().replace(
        'eds = "eds/generic-cia401-io.eds"', 'eds = "vendor-io.eds"').replace(
        '"0x6401:01"', '"0x2100:01"').replace('"0x6200:01"', '"0x2200:01"').replace(
        '"0x6411:01"', '"0x2110:01"'))
    plan = load_rig_config(path).canopen_plan()
    io = {p.name: [str(e.address) for e in p.entries] for p in plan.pdos_of("io")}
    assert io == {"RPDO 1": ["0x2200:01", "0x2110:01"], "TPDO 1": ["0x2100:01"]}


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_an_exact_frame_never_costs_more_than_the_worst_case(frame_id, data):
    exact = frame_bits_exact(frame_id, data)
    assert 47 + 8 * len(data) <= exact <= frame_bits_worst_case(len(data))
