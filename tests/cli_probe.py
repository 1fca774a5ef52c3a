"""Run many ``hilctl`` command lines in one child process, under one timeout.

A command that hangs on a FIFO or reads ``/dev/zero`` until memory runs out must fail its test,
not stop the suite: so the cases run in a child, which the parent kills at the timeout. One child
for all the cases (rather than one per case) because every ``hilctl`` start imports pydantic and
numpy for seconds on the test machine; the child prints a line before and after each case, so a
hang is pinned on the case it started last.

The child runs each command line through :func:`hilctl.cli.main` in its working directory and
reports, per case, the exit status, stderr, whether a traceback escaped, and every file or
directory the case created, changed or removed there (nothing may be left of a refused command).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import traceback
from pathlib import Path

GUARD_S = 600.0  # a failure guard only: the child ends when its cases have run
_MARK = "@cli-probe "  # the child's report lines, told from anything else on its stdout


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``root`` (not following links) → (size, mtime in ns)."""
    found = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            path = os.path.join(folder, name)
            st = os.lstat(path)
            found[os.path.relpath(path, root)] = (st.st_size, st.st_mtime_ns)
    return found


def run_cases(cases: dict[str, list[str]], cwd: Path, timeout_s: float = GUARD_S
              ) -> dict[str, dict]:
    """Each case's outcome: ``code``, ``err``, ``traceback`` (bool), ``touched`` (paths made,
    changed or removed under ``cwd``); a case the child did not finish has ``hung`` instead."""
    child = subprocess.Popen([sys.executable, __file__, str(cwd)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = child.communicate(json.dumps(cases), timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.kill()
        out, err = child.communicate()
    results: dict[str, dict] = {}
    started = None
    for line in out.splitlines():
        if not line.startswith(_MARK):
            continue
        record = json.loads(line[len(_MARK):])
        if "started" in record:
            started = record["started"]
        else:
            results[record.pop("case")] = record
            started = None
    if started is not None:
        results[started] = {"hung": True, "child_stderr": err[-2000:]}
    return results


def _child(cwd: Path) -> None:
    cases = json.loads(sys.stdin.read())
    os.chdir(cwd)
    from hilctl.cli import main

    for name, argv in cases.items():
        print(_MARK + json.dumps({"started": name}), flush=True)
        before = snapshot(cwd)
        err = io.StringIO()
        escaped = False
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:
                traceback.print_exc()
                escaped, code = True, -1
        after = snapshot(cwd)
        touched = sorted(p for p in before.keys() | after.keys() if before.get(p) != after.get(p))
        print(_MARK + json.dumps({"case": name, "code": code, "err": err.getvalue(),
                          "traceback": escaped or "Traceback" in err.getvalue(),
                          "touched": touched}), flush=True)


if __name__ == "__main__":
    _child(Path(sys.argv[1]))
