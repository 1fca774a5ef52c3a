"""The notebook example of docs/guide/export.md runs as it is written: its YAML blocks are
written to the files their first line names, its ``$ hilctl`` lines are run by the CLI, its
Python blocks are executed in order in one namespace, all in a fresh directory. An example that
no longer works, or whose assertions no longer hold, fails here."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from hilctl.cli import main

GUIDE = Path(__file__).resolve().parent.parent / "docs" / "guide" / "export.md"
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def test_the_notebook_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    kinds = []
    for kind, body in _BLOCK.findall(GUIDE.read_text()):
        kinds.append(kind)
        if kind == "yaml":
            name = body.splitlines()[0].removeprefix("# ").strip()
            Path(name).write_text(body)
        elif kind == "console":
            for line in body.splitlines():
                argv = shlex.split(line.removeprefix("$ "))
                assert argv[0] == "hilctl", line
                assert main(argv[1:]) == 0, line
        elif kind == "python":
            exec(compile(body, f"{GUIDE.name} block {len(kinds)}", "exec"), namespace)
    assert kinds.count("python") == 2 and kinds.count("console") == 2  # the example was found
    assert "steady apex" in capsys.readouterr().out
