"""A bad rig TOML is one line per problem naming the field, the value and what is allowed, and
``hilctl run --rig`` exits 2 with it: wrong types in every field, bad syntax, binary files."""

from __future__ import annotations

import pytest
from pydantic import BaseModel

import hilctl.commands.run
from hilctl.cli import main
from hilctl.drivers.config import MAX_RIG_FILE_BYTES, RigConfig, load_rig_config
from hilctl.drivers.interfaces import ConfigurationError


def _fields() -> list[tuple[str, str, type]]:
    """(table, field, annotation) of every leaf field a rig file can set."""
    out = []
    for table, info in RigConfig.model_fields.items():
        kind = info.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            out += [(table, name, f.annotation) for name, f in kind.model_fields.items()]
        else:
            out.append(("", table, kind))
    return out


def _wrong(kind: type) -> tuple[str, str]:
    """A TOML value of the wrong type for ``kind``, and how it reads back in the message."""
    return ("3", "3") if kind in (str, str | None) else ('"fast"', "'fast'")


def _toml(table: str, name: str, value: str) -> str:
    return f"[{table}]\n{name} = {value}\n" if table else f"{name} = {value}\n"


def refusal(tmp_path, text: str | bytes) -> str:
    path = tmp_path / "rig.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(ConfigurationError) as info:
        load_rig_config(path)
    return str(info.value)


@pytest.mark.parametrize(("table", "name", "kind"), _fields(),
                         ids=[f"{t}.{n}" if t else n for t, n, _ in _fields()])
def test_a_wrong_type_in_any_field_is_one_line_with_the_allowed_values(tmp_path, table, name,
                                                                        kind):
    value, shown = _wrong(kind)
    message = refusal(tmp_path, _toml(table, name, value))
    field = f"{table}.{name}" if table else name
    assert message.count("\n") == 0, message
    assert message.startswith(f"{field} = {shown}: "), message
    assert "; allowed " in message, message


@pytest.mark.parametrize(("text", "expected"), [
    ('[can]\nbitrate = "fast"\n', "can.bitrate = 'fast': Input should be a valid integer; "
                                  "allowed an integer in (0, 1e+06]"),
    ("[can]\nbitrate = true\n", "can.bitrate = True: Input should be a valid integer"),
    ('[timing]\nloop_hz = "2000"\n', "timing.loop_hz = '2000': Input should be a valid number"),
    ("[can]\ninterface = 3\n", "can.interface = 3: Input should be a valid string; allowed one "
                               "of socketcan, slcan, virtual"),
    ("can = 5\n", "can = 5: Input should be a valid dictionary or instance of CanConfig; "
                  "allowed a table [can] of interface, channel, bitrate, slcan_impl"),
    ("[can]\nspeed = 3\n", "can.speed = 3: Extra inputs are not permitted; allowed fields: "
                           "interface, channel, bitrate, slcan_impl"),
])
def test_the_message_says_what_is_allowed(tmp_path, text, expected):
    assert refusal(tmp_path, text).startswith(expected)


def test_every_problem_of_a_file_is_listed(tmp_path):
    lines = refusal(tmp_path, '[can]\nbitrate = "fast"\ninterface = 3\n[timing]\nloop_hz = "x"\n'
                    ).splitlines()
    assert [line.split(" = ")[0] for line in lines] == ["can.interface", "can.bitrate",
                                                        "timing.loop_hz"]


def test_invalid_toml_syntax_says_where(tmp_path):
    message = refusal(tmp_path, "[can\nbitrate = 1\n")
    assert "not TOML" in message and "line 1" in message


def test_a_binary_file_is_not_utf8_text(tmp_path):
    message = refusal(tmp_path, b"[can]\nchannel = \"\xff\xfe\"\n")
    assert "not UTF-8 text (byte 0xff at offset 17); allowed a TOML text file" in message


def test_a_huge_file_is_refused_unread(tmp_path):
    message = refusal(tmp_path, "#" * (MAX_RIG_FILE_BYTES + 10))
    assert f"larger than {MAX_RIG_FILE_BYTES} bytes" in message


@pytest.mark.parametrize("text", ['[can]\nbitrate = "fast"\n', b"\x00\xff\xfe binary"],
                         ids=["wrong type", "binary"])
def test_hilctl_run_exits_2_with_one_line_per_problem(tmp_path, capsys, monkeypatch, text):
    # a bench trial first asks for its preparation's calibration; the file is what is tested here
    monkeypatch.setattr(hilctl.commands.run, "require_calibration", lambda *args: None,
                        raising=False)
    path = tmp_path / "bad.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    assert main(["run", "--rig", str(path), "--duration-s", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hilctl run: ") and "Traceback" not in err
    assert "can.bitrate = 'fast'" in err or "not UTF-8 text" in err
