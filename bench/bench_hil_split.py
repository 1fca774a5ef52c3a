"""The thesis's HIL split on the rig emulator: apex and force chatter per coupling and cell.

Runs the real loop (drivers, codecs, safety) against the in-process rig emulator in lock-step on
a virtual clock, for G_n ∈ {1, 2, 4} × offset ∈ {0.05, 0.1}, with the tendon on the rig
(physical) and in software (virtual, the thesis's split): raw, with the force low-pass, and with
the implicit coupling. It prints the steady apex against ``hilctl simulate``'s and against the
physical-tendon rig's (the same rig, pulses and servo: what the coupling alone changes), and the
alternating force in stance (the Nyquist chatter: the RMS of the period-2 amplitude
(F_k − 2F_k−1 + F_k−2)/4 over stance ticks, ``loop_helpers.stance_alternation_n``). Figures only.

With ``--realtime`` each cell is one real ``hilctl run --rig sim`` instead: rig-sim in its own
process over pseudo-terminals, the loop at 2 kHz on the machine's clock (``--overrun-policy
skip``), so its figures move from run to run with the machine's load.

Each cell is also run as ``hilctl simulate --calibration`` would: the hopper on the preparation
the calibration fitted, through the same stimulation code (the prediction). A cell *agrees* when
both hop with steady apexes within 10 % of each other, or neither completes: the HIL trial
collapses or its leg sinks past the VCM's travel, and so does the prediction (the prediction's
MTC or fibre length leaves the same travel).

    python bench/bench_hil_split.py [--duration-s 15] [--stim-code recruitment|rate]
                                    [--seed N --calibration FILE]
                                    [--realtime [--no-phase-lock] [--keep-cpu-awake]]
                                    [--couplings NAME ...]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np
from loop_helpers import outcome, run_split_trial, stance_chatter_n

from hilctl.analysis.scoring import timing_summary
from hilctl.children import python_argv
from hilctl.commands.run import add_loop_timing_arguments, coupling_argv, loop_timing_argv
from hilctl.offline.trials import run_offline
from hilctl.recording.trial_log import read_trial_log
from hilctl.runs.calibration import load_calibration_file
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, StimCode

COUPLINGS = {
    "physical": {"series_elastic": "physical"},
    "virtual": {"series_elastic": "virtual"},
    "virtual+lp50": {"series_elastic": "virtual", "force_lowpass_hz": 50.0},
    "virtual+lp100": {"series_elastic": "virtual", "force_lowpass_hz": 100.0},
    "virtual+implicit": {"series_elastic": "virtual", "virtual_coupling": "implicit"},
}


def run_realtime_split_trial(trial: Trial, coupling: CouplingParams, *run_flags: str
                             ) -> tuple[str, float, dict]:
    """``run_split_trial``'s figures from a real-time ``hilctl run --rig sim``; the status also
    gives the share of samples that went round the loop in one period."""
    p = trial.params
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "split.mcap"
        result = subprocess.run(
            python_argv("hilctl.cli", "run", "--rig", "sim", "--gain", repr(p.gain),
                        "--offset", repr(p.offset), "--duration-s", repr(trial.duration_s),
                        "--out", str(out), "--overrun-policy", "skip", "--sample-timeout-ticks",
                        "4000", "--json", *coupling_argv(coupling), *run_flags),
            capture_output=True, text=True, check=False)
        if not out.exists():
            sys.exit(f"hilctl run failed:\n{result.stderr}")
        log = read_trial_log(out)
    summary = json.loads(result.stdout)
    one_period = timing_summary(log, p.dt_s)["one_period_share"]
    status = f"{outcome(summary['status'], summary['faults'], p.dt_s)}, {one_period:.0%} one-period"
    return (status, stance_chatter_n(log.columns["phase"], log.columns["force_n"]),
            trial_metrics(log.columns, p, summary["status"] == "collapsed"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=15.0)
    parser.add_argument("--stim-code", choices=[c.value for c in StimCode],
                        default=DEFAULT_STIM_CODE.value)
    parser.add_argument("--seed", type=int, default=0, help="the simulated preparation")
    parser.add_argument("--calibration", type=Path, metavar="FILE",
                        help="that preparation's calibration.json (default: the default "
                             "preparation's, for seed 0)")
    parser.add_argument("--realtime", action="store_true",
                        help="each cell one real-time hilctl run --rig sim over ptys")
    parser.add_argument("--couplings", nargs="+", choices=list(COUPLINGS), default=list(COUPLINGS),
                        help="the couplings to run (default all; the physical tendon first "
                             "gives the /physical column)")
    add_loop_timing_arguments(parser)  # with --realtime: passed on to hilctl run
    args = parser.parse_args()
    flags = loop_timing_argv(args)

    def run_cell(trial: Trial, coupling: CouplingParams) -> tuple[str, float, dict]:
        if args.realtime:
            return run_realtime_split_trial(trial, coupling, *flags, "--seed", str(args.seed))
        return run_split_trial(trial, coupling, args.seed)

    calibration = (load_calibration_file(args.calibration) if args.calibration
                   else default_calibration())
    stimulation = calibration.stimulation_map(StimCode(args.stim_code))
    fitted = PreparationParams.model_validate(calibration.model_fit.params)
    print(f"calibration {calibration.run_id}, {args.stim_code} code, seed {args.seed}")
    print(f"{'coupling':<16} {'G_n':>4} {'offset':>6} {'simulate mm':>11} {'predicted':>9} "
          f"{'HIL mm':>8} {'/predicted':>10} {'/physical':>9} {'chatter N':>9} agree  status")
    agreed = hopped = 0
    cells = [(gain, offset) for gain in (1.0, 2.0, 4.0) for offset in (0.05, 0.1)]
    physical: dict[tuple[float, float], float] = {}
    for name in args.couplings:
        fields = COUPLINGS[name]
        coupling = CouplingParams(**fields, stimulation=stimulation)
        for gain, offset in cells:
            trial = Trial(params=ModelParams(gain=gain, offset=offset),
                          duration_s=args.duration_s)
            ref = run_offline(trial).metrics["steady_apex_m"]
            predicted = run_offline(trial, prediction=(fitted, stimulation))
            within = _within_travel(predicted.series, coupling)
            status, chatter, metrics = run_cell(trial, coupling)
            apex = metrics["steady_apex_m"]
            pred = predicted.metrics["steady_apex_m"] if within else math.nan
            hil_ok = status.startswith("done")
            pred_ok = within and not predicted.series.collapsed
            agree = (hil_ok and pred_ok and abs(apex / pred - 1.0) <= 0.10) or (
                not hil_ok and not pred_ok)
            agreed += agree
            hopped += hil_ok and apex > 0.01
            physical.setdefault((gain, offset), apex)
            print(f"{name:<16} {gain:>4g} {offset:>6g} {ref * 1e3:>11.1f} {pred * 1e3:>9.1f} "
                  f"{apex * 1e3:>8.1f} {apex / pred:>10.2f} {apex / physical[gain, offset]:>9.2f} "
                  f"{chatter:>9.3f} {'yes' if agree else 'NO':>5}  {status}", flush=True)
        print(f"{name}: {agreed} of {len(cells)} cells agree, {hopped} hop", flush=True)
        agreed = hopped = 0


def _within_travel(series, coupling: CouplingParams) -> bool:
    """Whether the prediction's commanded length stays inside the VCM's ±3 mm travel."""
    stance = series["phase"] == 1
    length = series["l_mtc_m"] if coupling.series_elastic == "physical" else series["l_ce_m"]
    span = length[stance] - coupling.zero_m
    return bool(span.size == 0 or np.abs(span).max() <= SafetyLimits().travel_um * 1e-6)


if __name__ == "__main__":
    main()
