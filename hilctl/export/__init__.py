"""Trials into the field's own formats: NWB, Parquet, MATLAB ``.mat`` and CSV.

:func:`export` is ``hilctl export``: a trial file, a directory of them or a protocol run's id,
to one format. Output is written beside its destination under a temporary name and renamed
into place only when the whole of it is written, so a bad input (a damaged, cut-short or
foreign file, a run that is not there) or a full disk leaves no partial file behind.

The format modules are imported when asked for: pynwb, pyarrow and scipy take seconds.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hilctl.export.session import Session

FORMATS = ("nwb", "parquet", "mat", "csv")
#: Where ``hilctl protocol run`` keeps runs: DATA_DIR/protocol_runs/RUN_ID.
DEFAULT_DATA_DIR = Path("data")


def trial_files(target: str | Path, data_dir: Path = DEFAULT_DATA_DIR) -> tuple[list[Path], Path]:
    """The hopping-trial files TARGET names (a file, a run directory, a run id) and the path
    the export's name derives from; a run's isometric steps (twitches, tetani) are left out:
    they have no ticks."""
    from hilctl.commands.report import resolve
    from hilctl.errors import UserError

    files, _ = resolve(str(target), data_dir)
    if len(files) == 1 and Path(target).is_file():
        return files, files[0].with_suffix("")
    kinds = _step_kinds(files[0].parent)
    trials = [f for f in files
              if kinds.get(f.name, "trial") == "trial" and "hilctl.isometric" not in _metadata(f)]
    if not trials:
        raise UserError(f"TARGET {str(target)!r}: {files[0].parent} holds no hopping trial "
                        f"(only isometric steps)")
    return trials, files[0].parent / files[0].parent.name


def _step_kinds(run_dir: Path) -> dict[str, str]:
    """A protocol run's step files and their kinds (trial, twitch, tetanus, ...), from its
    journal: a real-time isometric step's file reads like a trial's."""
    import json

    journal = run_dir / "journal.jsonl"
    if not journal.is_file():
        return {}
    records = [json.loads(line) for line in journal.read_text().splitlines() if line.strip()]
    return {Path(r["out_path"]).name: str(r.get("kind")) for r in records
            if r.get("event") == "step_started" and "out_path" in r}


def _metadata(path: Path) -> dict:
    from hilctl.errors import UserError
    from hilctl.recording.trial_log import TrialFileError, read_trial_metadata

    try:
        return read_trial_metadata(path)
    except (TrialFileError, OSError) as exc:
        raise UserError(str(exc)) from None


def export(target: str | Path, to: str, out: str | Path | None = None, *,
           session: Session | None = None, data_dir: Path = DEFAULT_DATA_DIR) -> Path:
    """Export TARGET to format ``to``; returns the path written (a file, or a directory for
    CSV and for a run's Parquet files). UserError, nothing written, for any bad input."""
    from hilctl.errors import UserError
    from hilctl.export.session import Session
    from hilctl.recording.trial_log import TrialFileError

    if to not in FORMATS:
        raise UserError(f"--to {to!r}: must be one of {', '.join(FORMATS)}")
    paths, stem = trial_files(target, data_dir)
    module = importlib.import_module(f"hilctl.export.{to}")
    single_file = to in ("nwb", "mat") or (to == "parquet" and len(paths) == 1)
    # a run, and CSV always, is a directory
    destination = Path(out) if out is not None else Path(f"{stem}{module.SUFFIX}"
                                                          if single_file else f"{stem}-{to}")
    if out is not None:  # the Python API gets the check ``--out`` gets from argparse
        from hilctl.output_paths import OutputPathError, export_output

        try:
            export_output(str(destination))
        except OutputPathError as exc:
            raise UserError(f"--out {exc}") from None
    session = session or Session()
    try:
        with _atomic(destination, single_file) as tmp:
            if to == "nwb":
                module.write(paths, tmp, session, data_dir)
            elif to == "mat":
                module.write(paths, tmp, session)
            elif single_file:
                module.write_trial(paths[0], tmp, session)
            else:  # a directory of one file (set) per trial, named as the trial's file
                for path in paths:
                    module.write_trial(path, tmp / f"{path.stem}{module.MEMBER_SUFFIX}",
                                       session)
    except (TrialFileError, ValueError, KeyError) as exc:
        raise UserError(f"TARGET {str(target)!r}: cannot be exported: {exc}") from None
    return destination


@contextlib.contextmanager
def _atomic(destination: Path, single_file: bool) -> Iterator[Path]:
    """A temporary path beside ``destination`` (a file, or a directory made here), renamed to
    it when the block succeeds and removed when it does not."""
    from hilctl.errors import UserError

    parent = destination.parent
    if not parent.is_dir():
        raise UserError(f"--out {str(destination)!r}: {str(parent)!r} is not a directory")
    if destination.is_dir() and single_file:
        raise UserError(f"--out {str(destination)!r}: is a directory (give a file name)")
    # the suffix kept: pynwb warns about an NWB file not named .nwb
    tmp = parent / f".{destination.stem}.tmp-{os.getpid()}{destination.suffix}"
    try:
        if single_file:
            tmp.touch()
        else:
            tmp.mkdir()
    except OSError as exc:
        raise UserError(f"--out {str(destination)!r}: cannot write there "
                        f"({os.strerror(exc.errno) if exc.errno else exc})") from None
    try:
        yield tmp
        if not single_file and destination.is_dir():
            shutil.rmtree(destination)
        os.replace(tmp, destination)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise
