"""``hilctl ddf``: read an Aurora Scientific ``.ddf`` file, summarise it, optionally as MCAP."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer

from hilctl.analysis.aurora import FORCE_CHANNEL, POSITION_CHANNEL, DdfRecording, read_ddf
from hilctl.analysis.workloop import IsometricTiming, isometric_timing
from hilctl.errors import UserError
from hilctl.output_paths import trial_file

SAMPLE_TOPIC = "/ddf/sample"


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Read a DMC .ddf file: header, calibration table, protocol array and data "
        "in engineering units; for twitch and tetanus trials also time the "
        "contraction (workloopR's isometric_timing).")
    p.add_argument("file", metavar="FILE.ddf", help="the .ddf file")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--out", type=trial_file, metavar="FILE.mcap",
                   help="write the samples (one message per sample) and metadata to MCAP")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    recording = read_ddf(args.file)
    summary = describe(recording)
    if args.out:
        summary["out"] = str(write_mcap(recording, summary, Path(args.out)))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0


def timing_of(recording: DdfRecording) -> IsometricTiming | None:
    """Twitch: rise 10/90 %, relaxation 90/50 %; tetanus: rise only (workloopR's defaults)."""
    if recording.experiment == "workloop":
        return None
    relaxing = () if recording.experiment == "tetanus" else (90.0, 50.0)
    return isometric_timing(recording.time_s, recording.force_mn, recording.stim,
                            relaxing_pct=relaxing)


def describe(recording: DdfRecording) -> dict[str, Any]:
    summary: dict[str, Any] = {
        "file": str(recording.path),
        "version": recording.version,
        "experiment": recording.experiment,
        "header": recording.header,
        "sample_rate_hz": recording.sample_rate_hz,
        "n_samples": recording.n_samples,
        "duration_s": recording.n_samples / recording.sample_rate_hz,
        "channels": [
            {"name": c.name, "units": c.units, "scale_units_per_v": c.scale_units_per_v,
             "offset_v": c.offset_v, "tads": c.tads}
            for c in recording.calibration
        ],
        "protocol": [
            {"wait_s": s.wait_s, "action": s.action, "port": s.port,
             "parameters": list(s.parameters)}
            for s in recording.protocol
        ],
        "stimulus": recording.stimulus(),
        "stimulus_pulses": recording.stimulus_pulses(),
    }
    if recording.experiment == "workloop":
        summary["sine_wave"] = recording.sine_wave()
    timing = timing_of(recording)
    if timing is not None:
        summary["isometric_timing"] = {
            "time_stim_s": timing.time_stim_s, "force_stim_mn": timing.force_stim_mn,
            "time_peak_s": timing.time_peak_s, "force_peak_mn": timing.force_peak_mn,
            "time_to_peak_s": timing.time_to_peak_s,
            "rising": [vars(p) for p in timing.rising],
            "relaxing": [vars(p) for p in timing.relaxing],
        }
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"{summary['file']}: {summary['experiment']} ({summary['version']}), "
        f"{summary['n_samples']} samples at {summary['sample_rate_hz']:g} Hz "
        f"({summary['duration_s']:.4f} s)",
        "channels: " + ", ".join(f"{c['name']} {c['units'] or '-'} ×{c['scale_units_per_v']:g}"
                                 for c in summary["channels"] if c["scale_units_per_v"]),
        "protocol: " + "; ".join(f"{s['wait_s']:g} s {s['action']} {s['parameters']}"
                                 for s in summary["protocol"]),
    ]
    sine = summary.get("sine_wave")
    if sine:
        lines.append(f"sine wave: {sine['frequency_hz']:g} Hz, {sine['amplitude_mm']:g} mm, "
                     f"{sine['total_cycles']:g} cycles; {summary['stimulus_pulses']} pulses at "
                     f"{summary['stimulus']['frequency_hz']:g} Hz per cycle")
    timing = summary.get("isometric_timing")
    if timing:
        points = [f"rise {p['percent']:g}% {p['time_s']:.4f} s" for p in timing["rising"]]
        points += [f"relax {p['percent']:g}% {p['time_s']:.4f} s" for p in timing["relaxing"]]
        lines.append(f"stim {timing['time_stim_s']:.4f} s, peak {timing['force_peak_mn']:.1f} mN "
                     f"at {timing['time_peak_s']:.4f} s (time to peak "
                     f"{timing['time_to_peak_s'] * 1000:.1f} ms); " + ", ".join(points))
    if "out" in summary:
        lines.append(f"wrote {summary['out']}")
    return "\n".join(lines)


def _sample_fields(recording: DdfRecording) -> dict[str, np.ndarray]:
    """Message fields, units in the names; channels with scale 0 carry nothing and are left out."""
    fields = {"time_s": recording.time_s, "position_mm": recording.position_mm,
              "force_mn": recording.force_mn, "stim": recording.stim}
    for c in recording.calibration:
        if c.name not in (POSITION_CHANNEL, FORCE_CHANNEL) and c.scale_units_per_v != 0:
            fields[f"{c.name.lower()}_{c.units.lower() or 'v'}"] = recording.channels[c.name]
    return fields


def write_mcap(recording: DdfRecording, summary: dict[str, Any], path: Path) -> Path:
    """One JSON message per sample on ``/ddf/sample`` (what Foxglove's Plot panel wants), log time
    = sample time from the start of the recording; ``summary`` (from :func:`describe`) goes into
    a ``ddf`` metadata record so the file is self-describing.
    """
    fields = _sample_fields(recording)
    schema = {"type": "object", "title": "ddf_sample",
              "properties": {name: {"type": "number"} for name in fields}}
    step_ns = 1e9 / recording.sample_rate_hz
    columns = np.column_stack(list(fields.values())).tolist()
    names = list(fields)
    try:
        stream = path.open("wb")
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write ({exc.strerror})") from None
    with stream:
        writer = Writer(stream)
        writer.start(profile="", library="hilctl ddf")
        schema_id = writer.register_schema("ddf_sample", "jsonschema", json.dumps(schema).encode())
        channel_id = writer.register_channel(
            SAMPLE_TOPIC, "json", schema_id,
            metadata={"source": str(recording.path), "experiment": recording.experiment})
        for i, row in enumerate(columns):
            t_ns = round((i + 1) * step_ns)
            writer.add_message(channel_id, log_time=t_ns, publish_time=t_ns, sequence=i,
                               data=json.dumps(dict(zip(names, row, strict=True))).encode())
        writer.add_metadata("ddf", {
            "file": summary["file"], "version": summary["version"],
            "experiment": summary["experiment"],
            "sample_rate_hz": repr(summary["sample_rate_hz"]),
            "header": json.dumps(summary["header"]),
            "calibration": json.dumps(summary["channels"]),
            "protocol": json.dumps(summary["protocol"]),
            "stimulus": json.dumps(summary["stimulus"]),
        })
        writer.finish()
    return path
