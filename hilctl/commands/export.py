"""``hilctl export``: a trial, or a protocol run's trials, as NWB, Parquet, MATLAB or CSV."""

from __future__ import annotations

import argparse

from hilctl.export import DEFAULT_DATA_DIR, FORMATS
from hilctl.input_files import input_dir
from hilctl.output_paths import export_output


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Write TARGET (a trial's .mcap file, a directory of them, or the RUN_ID of a protocol "
        "run under DATA_DIR/protocol_runs/) in another tool's format: nwb (one NWB file, a "
        "row of its trials table per trial; nwbinspector-clean), parquet (the tick table, "
        "the metadata and events as file metadata; a directory of one file per trial for a "
        "run), mat (a .mat with a struct per trial) or csv (a directory: ticks, events and "
        "metadata per trial). Nothing is left behind when the input is bad, and nothing an "
        "export did not make is overwritten.")
    p.add_argument("target", metavar="TRIAL.mcap|RUN_DIR|RUN_ID")
    p.add_argument("--to", required=True, choices=FORMATS, help="the format")
    p.add_argument("--out", metavar="PATH", type=export_output,
                   help="where to write (default: beside the trial, or in the run directory, "
                        "named after it)")
    p.add_argument("--data-dir", type=input_dir, default=str(DEFAULT_DATA_DIR), metavar="DIR",
                   help="where protocol runs and calibrations live (default %(default)s)")
    nwb = p.add_argument_group("NWB session and subject")
    nwb.add_argument("--experimenter", help="who ran the experiment ('Last, First')")
    nwb.add_argument("--lab", help="the lab")
    nwb.add_argument("--institution", help="the institution")
    nwb.add_argument("--subject-id", metavar="LABEL",
                     help="the preparation's label (default: the simulated preparation's seed)")
    nwb.add_argument("--description", help="the session's description (default: what hilctl "
                                           "knows of it)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hilctl.export import export
    from hilctl.export.session import Session

    session = Session(experimenter=args.experimenter, lab=args.lab,
                      institution=args.institution, subject_id=args.subject_id,
                      description=args.description)
    out = export(args.target, args.to, args.out, session=session, data_dir=args.data_dir)
    print(f"wrote {out}")
    return 0
