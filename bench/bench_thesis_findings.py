"""The thesis's experimental findings (Wongviriyawong 2007, Figs 4-6 to 4-11) on the simulated
preparation: each trial one ``hilctl run --rig lockstep`` of a fresh preparation (the default
one, or ``--seed``), beside ``hilctl simulate --calibration`` of the same preparation (the
prediction) and plain ``hilctl simulate`` (the first-order muscle). Figures only.

* the work loop at G_n 0.5, offset 0.1: nearly spring-like (small hysteresis, straight);
* the steady apex from three initial heights (it should not depend on them);
* apex and hop frequency against the gain (apex rising, frequency falling in the thesis);
* apex against the offset.

    python bench/bench_thesis_findings.py [--seed N --calibration FILE] [--duration-s 15]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

from hilctl.children import python_argv
from hilctl.offline.trials import run_offline
from hilctl.runs.calibration import load_calibration_file
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams


def hil_metrics(args: argparse.Namespace, gain: float, offset: float, height_m: float) -> dict:
    """The §9 metrics of one lock-step trial, through the CLI a lab would use."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "t.mcap"
        run = python_argv("hilctl.cli", "run", "--rig", "lockstep", "--seed", str(args.seed),
                          "--gain", repr(gain), "--offset", repr(offset),
                          "--initial-height-m", repr(height_m),
                          "--duration-s", repr(args.duration_s), "--out", str(out))
        if args.calibration:
            run += ["--calibration", str(args.calibration)]
        subprocess.run(run, capture_output=True, check=False)
        if not out.exists():
            return {"status": "no file"}
        result = subprocess.run(python_argv("hilctl.cli", "analyze", str(out), "--json"),
                                capture_output=True, text=True, check=False)
    return json.loads(result.stdout) if result.returncode == 0 else {"status": "damaged"}


def row(label: str, hil: dict, predicted: dict, plain: dict) -> str:
    def apex(m: dict) -> str:
        value = m.get("steady_apex_m")
        return f"{value * 1e3:7.1f}" if isinstance(value, float) else "      —"

    def freq(m: dict) -> str:
        value = m.get("hop_frequency_hz")
        return f"{value:5.2f}" if isinstance(value, float) else "    —"

    wl = hil.get("work_loop") or {}
    hysteresis, r2 = (wl.get(k) if isinstance(wl.get(k), float) else float("nan")
                      for k in ("hysteresis", "linearity_r2"))
    return (f"{label:<24} {apex(hil)} {freq(hil)} {apex(predicted)} {freq(predicted)} "
            f"{apex(plain)} {freq(plain)}   {hysteresis:.2f} {r2:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--calibration", type=Path, help="that seed's calibration.json")
    parser.add_argument("--duration-s", type=float, default=15.0)
    args = parser.parse_args()
    cal = load_calibration_file(args.calibration) if args.calibration else default_calibration()
    prediction = (PreparationParams.model_validate(cal.model_fit.params), cal.stimulation_map())

    def cell(label: str, gain: float, offset: float, height_m: float = 1.2) -> None:
        trial = Trial(params=ModelParams(gain=gain, offset=offset), initial_height_m=height_m,
                      duration_s=args.duration_s)
        predicted = run_offline(trial, prediction=prediction).metrics
        print(row(label, hil_metrics(args, gain, offset, height_m), predicted,
                  run_offline(trial).metrics), flush=True)

    print(f"seed {args.seed}, calibration {cal.run_id}, {args.duration_s:g} s lock-step trials")
    print(f"{'cell':<24} {'HIL mm':>7} {'Hz':>5} {'pred mm':>7} {'Hz':>5} {'plain':>7} "
          f"{'Hz':>5}   hyst   R²")
    cell("work loop G 0.5 o 0.1", 0.5, 0.1)
    for height in (1.0395, 1.1385, 1.188):
        cell(f"height {height:g} m (G4 o0.1)", 4.0, 0.1, height)
    for gain in (1.0, 2.0, 4.0, 6.0, 8.0):
        cell(f"gain {gain:g} (o0.1)", gain, 0.1)
    for offset in (0.05, 0.1, 0.2, 0.3):
        cell(f"offset {offset:g} (G4)", 4.0, offset)


if __name__ == "__main__":
    main()
