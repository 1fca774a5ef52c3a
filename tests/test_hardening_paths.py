"""Every path flag of every command (issue 26, D11 and D12): an output path is checked before the
work starts (one message naming the flag, exit 2), nothing the user named is deleted or
overwritten unless it is what the command makes, and the control socket replaces only a stale
socket.

The flags are read from the argparse parsers, so a new one is covered as it is added: every flag
whose metavar names a path must either have one of :mod:`hilctl.output_paths`' checks as its
type (and is then tried against every bad output below), or be listed as an input in
tests/test_hardening_inputs.py (and is tried there against every special file).

The tests run as root, for whom ``os.access`` and permission bits allow everything: "cannot be
written" is tried where root is refused too, a path under a regular file (ENOTDIR) and a path in
``/proc`` (no file can be created there); a read-only bind mount needs privileges the test
machine's sandbox does not give.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from hilctl.cli import build_parser, main
from hilctl.input_files import input_dir
from hilctl.output_paths import (
    MAX_SOCKET_PATH_BYTES,
    OutputFile,
    OutputPathError,
    claim_socket,
    output_dir,
    socket_path,
)
from hilctl.runtime.command_socket import CommandServer

#: A metavar that names a file, a directory or a socket (``TRIAL.mcap``, ``DIR``, ``YAML``...).
PATH_METAVAR = re.compile(r"DIR|FILE|PATH|YAML|\.[a-z]+\b")
#: Flags that name a path whatever their metavar says.
PATH_DESTS = ("out", "data_dir", "plots", "socket", "control_socket")


def names_a_path(action: argparse.Action) -> bool:
    return bool(PATH_METAVAR.search(str(action.metavar or ""))) or action.dest in PATH_DESTS


def path_flags() -> Iterator[tuple[tuple[str, ...], argparse.Action]]:
    """(the sub-command's words, the action) of every flag or positional naming a path."""
    def walk(parser: argparse.ArgumentParser, words: tuple[str, ...]):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from walk(sub, (*words, name))
            elif names_a_path(action):
                yield words, action
    yield from walk(build_parser(), ())


def output_flags(kind) -> list[tuple[tuple[str, ...], str]]:
    found = [(words, action.option_strings[0]) for words, action in path_flags()
             if action.option_strings and _kind(action.type) == kind]
    assert found, kind
    return found


def _kind(check) -> str | None:
    if isinstance(check, OutputFile):
        return "file"
    return {output_dir: "dir", socket_path: "socket", input_dir: "data dir to read"}.get(check)


def flag_id(case) -> str:
    words, flag = case
    return " ".join(words) + " " + flag


def test_every_path_flag_is_checked_as_an_output_or_tried_as_an_input():
    from test_hardening_inputs import INPUTS

    unchecked = {" ".join(words) + " " + (action.option_strings or [action.dest])[0]
                 for words, action in path_flags() if _kind(action.type) is None}
    assert unchecked == set(INPUTS)


@pytest.fixture
def spots(tmp_path: Path) -> dict[str, Path]:
    """Bad places to write, each standing for what the issue found."""
    precious = tmp_path / "precious.txt"
    precious.write_text("data\n")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    live = tmp_path / "live.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(live))
    listener.listen(1)
    yield {"directory": tmp_path, "missing parent": tmp_path / "no" / "x.out",
           "device": Path("/dev/full"), "null device": Path("/dev/null"), "fifo": fifo,
           "under a file": precious / "x.out", "in /proc": Path("/proc/hilctl-x.out"),
           "300-character name": tmp_path / ("n" * 300), "not ours": precious,
           "live socket": live}
    listener.close()


BAD_FOR = {
    "file": ["directory", "missing parent", "device", "null device", "fifo", "under a file",
             "in /proc", "300-character name", "not ours", "live socket"],
    "dir": ["not ours", "device", "null device", "fifo", "under a file", "in /proc",
            "300-character name", "live socket"],
    "data dir to read": ["not ours", "device", "fifo", "under a file", "live socket"],
    "socket": ["not ours", "directory", "missing parent", "device", "fifo", "under a file",
               "in /proc", "300-character name", "live socket"],
}


def refused(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as info:
        main(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("kind", sorted(BAD_FOR))
def test_each_output_flag_refuses_every_bad_path_before_the_work_starts(kind, spots, capsys):
    for words, flag in output_flags(kind):
        for name in BAD_FOR[kind]:
            err = refused([*words, flag, str(spots[name])], capsys)
            message = err.strip().splitlines()[-1]
            assert f"error: argument {flag}: " in message, (words, flag, name, err)
            assert len(message) < 600, (words, flag, name)  # the 300-character name is cut
    assert (spots["not ours"]).read_text() == "data\n"


def test_a_file_of_the_kind_the_command_makes_is_replaced(tmp_path):
    trial = tmp_path / "old.mcap"
    trial.write_bytes(b"\x89MCAP0\r\n" + b"x" * 10)
    check = OutputFile(b"\x89MCAP0\r\n", "an MCAP")
    assert check(str(trial)) == trial
    assert check(str(tmp_path / "new.mcap")) == tmp_path / "new.mcap"
    (tmp_path / "empty.mcap").touch()
    assert check(str(tmp_path / "empty.mcap"))


def test_an_output_directory_is_made_under_its_nearest_existing_directory(tmp_path):
    assert output_dir(str(tmp_path / "a" / "b")) == tmp_path / "a" / "b"
    with pytest.raises(OutputPathError, match="a part of the path is a file"):
        (tmp_path / "f").write_text("")
        output_dir(str(tmp_path / "f" / "b"))


# -- D12: the control socket -----------------------------------------------------------------------


def test_the_control_socket_never_deletes_the_file_named(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("precious.txt").write_text("data\n")
    err = refused(["run", "--rig", "lockstep", "--duration-s", "0.1", "--out", "t.mcap",
                   "--control-socket", "precious.txt"], capsys)
    assert "refusing to replace it" in err
    assert Path("precious.txt").read_text() == "data\n"
    assert not Path("t.mcap").exists()  # refused before the trial


def test_the_command_server_refuses_a_file_put_there_after_the_flags_were_read(tmp_path):
    """The check runs again where the socket is bound: a file that appeared since is kept."""
    path = tmp_path / "later.txt"
    path.write_text("data\n")
    with pytest.raises(OutputPathError, match="refusing to replace it"):
        CommandServer(path, lambda request, reply: None)
    assert path.read_text() == "data\n"


def test_a_stale_socket_is_replaced_and_a_live_one_refused(tmp_path):
    stale = tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as old:
        old.bind(str(stale))  # closed without unlinking: what a killed process leaves
    claim_socket(stale)
    assert not stale.exists()
    server = CommandServer(stale, lambda request, reply: None)
    try:
        with pytest.raises(OutputPathError, match="another process listens on"):
            CommandServer(stale, lambda request, reply: None)
        assert stale.exists()
    finally:
        server.close()


def test_a_control_socket_path_over_the_unix_limit_is_refused_naming_it(tmp_path, capsys):
    long = str(tmp_path / ("s" * MAX_SOCKET_PATH_BYTES))
    err = refused(["run", "--rig", "lockstep", "--control-socket", long], capsys)
    assert f"at most {MAX_SOCKET_PATH_BYTES} bytes (AF_UNIX)" in err


def test_a_run_with_a_stale_control_socket_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as old:
        old.bind("ctl.sock")
    status = main(["run", "--rig", "lockstep", "--duration-s", "0.05", "--out", "t.mcap",
                   "--control-socket", "ctl.sock", "--json"])
    assert status == 0, capsys.readouterr().err
    assert Path("t.mcap").is_file()


# -- D11: the data directory of a protocol run -----------------------------------------------------


@pytest.mark.parametrize("spot", ["not ours", "under a file", "in /proc"])
def test_protocol_run_data_dir_on_a_file_or_an_unwritable_folder_is_refused(spot, spots, capsys):
    err = refused(["protocol", "run", "fatigue_monitor", "--data-dir", str(spots[spot])], capsys)
    assert "OperationalError" not in err
    assert "argument --data-dir" in err
