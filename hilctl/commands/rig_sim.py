"""``hilctl rig-sim``: run the simulated rig (SLCAN adapter + stimulator on ptys or TCP)."""

from __future__ import annotations

import argparse
import sys

from hilctl.children import die_with_parent
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.plant import PlantConfig, SeriesElastic
from hilctl.drivers.sim.process import DEFAULT_TRANSPORT, TRANSPORTS, serve
from hilctl.errors import UserError
from hilctl.runtime.rt import CpuAwake
from hilctl.virtual_env.hil import vcm_zero_defaults_mm


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Open pseudo-terminals (or TCP ports) that behave like the rig's SLCAN adapter (VCM "
        "drive, encoder, load cell) and its stimulator; print one JSON line with their "
        "addresses and run until SIGINT/SIGTERM.")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and faults (default 0)")
    p.add_argument("--faults", default="", metavar="SPEC",
                   help="e.g. drop=0.01,corrupt=0.001,latency_ms=2,stuck_loadcell_after_s=1,"
                        "nack=0.05,disconnect_after_s=1.5")
    p.add_argument("--series-elastic", choices=[m.value for m in SeriesElastic],
                   default=SeriesElastic.PHYSICAL.value,
                   help="tendon in the plant (physical) or left to the controller (virtual)")
    p.add_argument("--vcm-zero-mm", type=float, default=None,
                   help=f"muscle length at VCM position 0 (default {vcm_zero_defaults_mm()})")
    p.add_argument("--f-max-pps", type=float, default=PlantConfig().f_max_pps, metavar="PPS",
                   help="pulse rate that means full activation (default %(default)g); the "
                        "stimulator link's baud rate is sized for it")
    p.add_argument("--plant-json", default=None, metavar="JSON",
                   help="the whole plant configuration as JSON (how hilctl starts rig-sim); "
                        "replaces --series-elastic, --vcm-zero-mm and --f-max-pps")
    p.add_argument("--keep-cpu-awake", action="store_true",
                   help="keep the rig's CPU from idling while a master drives it (a SCHED_IDLE "
                        "spinner), so that its clock wakes on time on a VM guest")
    p.add_argument("--transport", choices=tuple(TRANSPORTS), default=DEFAULT_TRANSPORT,
                   help="pty: a pseudo-terminal per link; tcp: a 127.0.0.1 port per link "
                        "(socket://127.0.0.1:PORT); unix: a Unix socket per link "
                        "(unix://PATH: no kernel worker in the path) (default %(default)s)")
    p.add_argument("--rests-on-stdin", action="store_true",
                   help="read protocol rests as JSON lines on stdin ({\"rest_s\": S}: the "
                        "preparation recovers S more seconds) and answer each on stdout; how "
                        "a time-scaled protocol run gives the simulated tissue its whole rest")
    p.set_defaults(run=run, log_prefix="rig-sim")


def run(args: argparse.Namespace) -> int:
    try:
        faults = FaultSpec.parse(args.faults)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.plant_json is not None:
        plant = PlantConfig.model_validate_json(args.plant_json)
    else:
        zero_m = None if args.vcm_zero_mm is None else args.vcm_zero_mm * 1e-3
        plant = PlantConfig(series_elastic=SeriesElastic(args.series_elastic),
                            vcm_zero_m=zero_m, f_max_pps=args.f_max_pps)
    return serve(args.seed, faults, plant, die_with_parent=die_with_parent,
                 keep_awake=CpuAwake if args.keep_cpu_awake else None,
                 transport=args.transport,
                 rests_fd=sys.stdin.fileno() if args.rests_on_stdin else None)
