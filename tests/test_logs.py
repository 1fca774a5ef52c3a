"""A process's log lines read as its messages always have: ``prefix: message`` on stderr."""

from __future__ import annotations

import contextlib
import io
import logging

import pytest

from hilctl import cli, logs


@pytest.fixture(autouse=True)
def _restore_logging():
    root = logging.getLogger()
    handlers, levels = list(root.handlers), {
        name: logging.getLogger(name).level for name in logs.OWN_LOGGERS}
    yield
    root.handlers[:] = handlers
    for name, level in levels.items():
        logging.getLogger(name).setLevel(level)


def _stderr_of(emit) -> str:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        emit()
    return err.getvalue()


def test_lines_carry_the_prefix_and_a_warning_its_level():
    logs.configure("hilctl loop")
    text = _stderr_of(lambda: (
        logging.getLogger("hilctl.runtime.manager").warning("%s; running with reduced guarantees",
                                                            "mlockall refused"),
        logging.getLogger("hilctl.recording.recorder").info("%d ticks to %s", 3, "t.mcap")))
    assert text.splitlines() == [
        "hilctl loop: warning: mlockall refused; running with reduced guarantees",
        "hilctl loop: 3 ticks to t.mcap"]


def test_only_our_own_information_lines_are_shown():
    logs.configure("recorder")
    text = _stderr_of(lambda: (
        logging.getLogger("some_library").info("chatter"),
        logging.getLogger("__main__").info("the module run with python -m"),
        logging.getLogger("some_library").warning("worth knowing")))
    assert text.splitlines() == ["recorder: the module run with python -m",
                                 "recorder: warning: worth knowing"]


def test_configuring_again_replaces_the_handler():
    logs.configure("first")
    logs.configure("second")
    text = _stderr_of(lambda: logging.getLogger("hilctl.drivers.rig").error("link down"))
    assert text.splitlines() == ["second: error: link down"]


def test_the_cli_names_the_command_and_rig_sim_its_own_prefix(tmp_path):
    missing = tmp_path / "none.mcap"
    assert _stderr_of(lambda: cli.main(["replay", str(missing)])).startswith("hilctl replay: ")
    text = _stderr_of(lambda: logging.getLogger("hilctl.x").warning("late"))
    assert text == "hilctl replay: warning: late\n"
    assert cli.build_parser("rig-sim").parse_args(["rig-sim"]).log_prefix == "rig-sim"
