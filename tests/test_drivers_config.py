"""Bad rig configuration is refused with a message naming the field, the value and the options."""

from __future__ import annotations

import os
import re
import socket
from pathlib import Path

import pytest

from hilctl.drivers.can.slcan_fast import FastSlcanBus
from hilctl.drivers.config import load_rig_config, rig_config
from hilctl.drivers.interfaces import (
    ConfigurationError,
    ForceSensor,
    LifecycleError,
    LifecycleState,
    PositionActuator,
    PositionSensor,
    PulseTrain,
    Stimulator,
)
from hilctl.drivers.rig import open_rig
from hilctl.drivers.sim.inprocess import InProcessRig


def test_unknown_interface() -> None:
    with pytest.raises(ConfigurationError, match=r"can.interface = 'foo': unknown; choose one "
                                                 r"of socketcan, slcan, virtual"):
        rig_config({"can": {"interface": "foo"}})


def test_over_budget_bus() -> None:
    with pytest.raises(ConfigurationError, match=r"can.bitrate = 500000: .* load the bus 122%; "
                                                 r"the limit is 70%"):
        rig_config({"can": {"bitrate": 500_000}})


def test_bus_load_of_the_default_rig() -> None:
    assert rig_config({}).bus_load == pytest.approx(0.61)


def test_slow_stimulator_link() -> None:
    with pytest.raises(ConfigurationError, match=r"stimulator.baudrate = 9600: too slow"):
        rig_config({"stimulator": {"baudrate": 9600}})


def test_replies_read_less_often_than_they_expire() -> None:
    with pytest.raises(ConfigurationError, match=r"timing.reply_read_ticks = 40: must be below "
                                                 r"timing.ack_timeout_ticks = 40"):
        rig_config({"timing": {"reply_read_ticks": 40}})


def test_missing_stimulator_port(tmp_path: Path) -> None:
    config = rig_config({"stimulator": {"port": str(tmp_path / "ttyNOPE")}})
    with pytest.raises(ConfigurationError, match=r"stimulator.port = '.*ttyNOPE': no such device"):
        open_rig(config)


def test_missing_can_channel(tmp_path: Path) -> None:
    rig = InProcessRig()
    try:
        config = rig_config({"can": {"interface": "slcan", "channel": str(tmp_path / "ttyX")}})
        io = open_rig(config, stimulator_port=rig.host_serial, pump=rig.tick)
        with pytest.raises(ConfigurationError, match=r"can.channel = '.*ttyX': no such device"):
            io.configure()
    finally:
        rig.close()


def test_socketcan_is_python_cans_and_its_refusal_names_the_channel() -> None:
    """No CAN interface of that name (or no CAN in the kernel): refused, naming the field."""
    rig = InProcessRig()
    try:
        config = rig_config({"can": {"interface": "socketcan", "channel": "hilctl-none0"}})
        io = open_rig(config, stimulator_port=rig.host_serial, pump=rig.tick)
        with pytest.raises(ConfigurationError,
                           match=r"can.channel = 'hilctl-none0' \(interface socketcan\): "):
            io.configure()
    finally:
        rig.close()


def _port_nobody_listens_on() -> int:
    with socket.create_server(("127.0.0.1", 0)) as server:
        return server.getsockname()[1]


def test_socket_urls_are_rig_sim_links_in_a_rig_file(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text('[can]\ninterface = "slcan"\nchannel = "socket://127.0.0.1:40001"\n'
                   '[stimulator]\nport = "socket://127.0.0.1:40002"\n')
    config = load_rig_config(rig)
    assert config.can.channel == "socket://127.0.0.1:40001"
    assert config.stimulator.port == "socket://127.0.0.1:40002"


@pytest.mark.parametrize(("section", "field", "url"), [
    ("can", "channel", "socket://127.0.0.1:70000"),
    ("can", "channel", "socket://127.0.0.1"),
    ("stimulator", "port", "socket://:5000"),
    ("stimulator", "port", "unix://relative.sock"),
])
def test_a_malformed_socket_url_is_refused_with_the_form(section: str, field: str,
                                                         url: str) -> None:
    data = {section: {field: url, **({"interface": "slcan"} if section == "can" else {})}}
    with pytest.raises(ConfigurationError, match=re.escape(
            f"{section}.{field} = {url!r}: not socket://HOST:PORT with PORT in [1, 65535], "
            f"or unix:///ABSOLUTE/PATH")):
        rig_config(data)


def test_a_socket_url_is_an_slcan_link_only() -> None:
    with pytest.raises(ConfigurationError, match=r"can.channel = 'socket://127.0.0.1:5000': a "
                                                 r"socket URL is an SLCAN link; allowed with "
                                                 r"can.interface = 'slcan', not 'socketcan'"):
        rig_config({"can": {"interface": "socketcan", "channel": "socket://127.0.0.1:5000"}})


@pytest.mark.parametrize("kind", ["tcp", "unix"])
def test_nobody_listening_on_the_stimulators_url_is_a_configuration_error(kind, tmp_path
                                                                          ) -> None:
    url = (f"socket://127.0.0.1:{_port_nobody_listens_on()}" if kind == "tcp"
           else f"unix://{tmp_path / 'nobody.sock'}")
    with pytest.raises(ConfigurationError, match=re.escape(f"stimulator.port = {url!r}: ")):
        open_rig(rig_config({"stimulator": {"port": url}}))


def test_nobody_listening_on_the_can_url_is_a_configuration_error() -> None:
    url = f"socket://127.0.0.1:{_port_nobody_listens_on()}"
    rig = InProcessRig()
    try:
        io = open_rig(rig_config({"can": {"interface": "slcan", "channel": url}}),
                      stimulator_port=rig.host_serial, pump=rig.tick)
        with pytest.raises(ConfigurationError, match=re.escape(f"can.channel = {url!r}")):
            io.configure()
    finally:
        rig.close()


def test_silent_tty_is_not_an_slcan_adapter() -> None:
    master, slave = os.openpty()
    try:
        with pytest.raises(Exception, match=r"no SLCAN adapter answered b'C' within 0.1 s"):
            FastSlcanBus(os.ttyname(slave), open_timeout_s=0.1)
    finally:
        os.close(master)
        os.close(slave)


def test_toml_round_trip_and_errors(tmp_path: Path) -> None:
    good = tmp_path / "rig.toml"
    good.write_text('[can]\ninterface = "socketcan"\nchannel = "can0"\n'
                    '[load_cell]\noffset_counts = 120\nn_per_count = 1e-6\n')
    config = load_rig_config(good)
    assert config.can.interface == "socketcan"
    assert config.load_cell.force_n(1120) == pytest.approx(1e-3)
    bad = tmp_path / "bad.toml"
    bad.write_text('[timing]\nloop_hz = -1\n[encoder]\nspeed = 3\n')
    with pytest.raises(ConfigurationError) as info:
        load_rig_config(bad)
    assert "timing.loop_hz = -1: Input should be greater than 0" in str(info.value)
    assert "encoder.speed = 3: Extra inputs are not permitted" in str(info.value)
    with pytest.raises(ConfigurationError, match=r"(?i)No such file"):
        load_rig_config(tmp_path / "none.toml")


def _held_sample(rig: InProcessRig, io, ticks: int = 20):
    """Activate ``io`` and hold the VCM at zero for ``ticks``; the last sample."""
    io.configure()
    io.activate()
    for _ in range(ticks):
        io.write(0.0, True, False)
        rig.tick()
        sample = io.read()
    return sample


def test_devices_implement_the_protocols_and_tare() -> None:
    rig = InProcessRig()
    io = rig.open(load_cell={"offset_counts": 0})  # not calibrated: it reads the bridge offset
    try:
        assert isinstance(io.can, ForceSensor)
        assert isinstance(io.can, PositionSensor)
        assert isinstance(io.can, PositionActuator)
        assert isinstance(io.stimulator, Stimulator)
        sample = _held_sample(rig, io)
        assert sample.force_n > 5e-3  # 12 345 counts: the simulated bridge's offset
        cal = io.can.tare()
        assert cal.force_n(sample.raw_counts) == 0.0
        assert io.can.read_force()[0] == 0.0
    finally:
        io.close()
        rig.close()


def test_the_in_process_rig_reads_its_plants_force() -> None:
    """Calibrated as rig-sim's load cell is: the bridge offset (12 345 counts, 7.4 mN) is not
    force. (Read as force, it once moved the lock-step apex at G_n 1, offset 0.05 by 16 %.)"""
    rig = InProcessRig()
    io = rig.open()
    try:
        sample = _held_sample(rig, io)
        assert abs(sample.force_n - rig.emulator.plant.force_n) < 3e-3  # noise σ 0.5 mN
    finally:
        io.close()
        rig.close()


def test_lifecycle_is_enforced() -> None:
    rig = InProcessRig()
    io = rig.open()
    try:
        with pytest.raises(LifecycleError, match=r"RigIO.activate\(\) in state unconfigured"):
            io.activate()
        io.configure()
        with pytest.raises(LifecycleError, match=r"\(enable=True\) in state inactive"):
            io.write(0.0, True, False)
        io.activate()
        io.write(0.0, True, False)
        io.deactivate()
        assert io.state is LifecycleState.INACTIVE
        with pytest.raises(LifecycleError, match=r"trigger\(\) in state inactive"):
            io.stimulator.trigger()
    finally:
        io.close()
        rig.close()
    assert io.state is LifecycleState.FINALIZED


def test_a_new_train_takes_effect_at_the_next_activate() -> None:
    rig = InProcessRig()
    io = rig.open()
    try:
        io.configure()
        io.stimulator.configure_train(PulseTrain(pulse_width_us=100, amplitude_mv=500,
                                                 pulses_per_trigger=3))
        io.activate()
        io.write(0.0, True, True)
        for _ in range(3):
            rig.tick()
            io.read()
        assert rig.emulator.stim_node.pulses_delivered == 3
    finally:
        io.close()
        rig.close()
