"""``hilctl calibration``: the stimulation calibrations made on this rig's preparations.

``list`` shows every calibration in the data directory's registry, newest first; ``show`` prints
one (a run id, a ``calibration.json`` file, or by default the latest): the twitch, the
force–frequency and recruitment curves, and the preparation model fitted to them.
"""

from __future__ import annotations

import argparse
import json

from hilctl.input_files import input_dir
from hilctl.runs.calibration import list_calibrations, resolve_calibration
from hilctl.virtual_env.stimulation import Calibration


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.splitlines()[0]
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    ls = sub.add_parser("list", help="every calibration, newest first")
    show = sub.add_parser("show", help="one calibration (default: the latest)")
    show.add_argument("ref", nargs="?", metavar="RUN_ID|FILE")
    for q in (ls, show):
        q.add_argument("--data-dir", type=input_dir, default="data", metavar="DIR",
                       help="the registry's directory (default %(default)s)")
        q.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(run=run_list)
    show.set_defaults(run=run_show)


def run_list(args: argparse.Namespace) -> int:
    calibrations = list_calibrations(args.data_dir)
    if args.json:
        print(json.dumps([_row(c) for c in calibrations]))
        return 0
    if not calibrations:
        print(f"no calibrations in {args.data_dir / 'registry.sqlite'}")
    for c in calibrations:
        r = _row(c)
        print(f"{c.run_id}  {c.created}  twitch {r['twitch_peak_n']:.3f} N, fused "
              f"{r['fused_force_n']:.3f} N at {r['max_rate_pps']:g} pps, rig {c.rig or '?'}")
    return 0


def _row(c: Calibration) -> dict:
    return {"run_id": c.run_id, "created": c.created, "rig": c.rig,
            "twitch_peak_n": c.twitch.peak_force_n,
            "fused_force_n": c.force_frequency[-1].plateau_force_n,
            "max_rate_pps": c.force_frequency[-1].rate_pps}


def run_show(args: argparse.Namespace) -> int:
    c = resolve_calibration(args.ref, args.data_dir)
    if args.json:
        print(c.model_dump_json())
        return 0
    t = c.twitch
    lines = [f"calibration {c.run_id} ({c.created}, rig {c.rig or '?'}), "
             f"{c.pulse_width_us} µs pulses",
             f"  twitch: peak {t.peak_force_n:.3f} N, time to peak {t.time_to_peak_s * 1e3:.1f} "
             f"ms, half relaxation {t.half_relaxation_s * 1e3:.1f} ms",
             f"  force-frequency at {c.amplitude_v:g} V:"]
    lines += [f"    {p.rate_pps:6g} pps  plateau {p.plateau_force_n:.3f} N  ripple "
              f"{p.ripple * 100:5.1f} %" for p in c.force_frequency]
    lines.append(f"  recruitment at {c.recruitment_rate_pps:g} pps:")
    lines += [f"    {p.amplitude_v:6g} V    {p.force_n:.3f} N" for p in c.recruitment]
    if c.model_fit is not None:
        fit = c.model_fit
        lines.append(f"  model fit: RMS error {fit.rms_error_n * 1e3:.1f} mN; "
                     + ", ".join(f"{k} {v:.4g}" for k, v in fit.params.items()))
    print("\n".join(lines))
    return 0
