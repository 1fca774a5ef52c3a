"""Parameter sweeps: a grid of offline trials, run in parallel, resumable, saved as CSV and JSON.

Each cell is one ``hilctl simulate`` trial; the batch engine (:mod:`hilctl.offline.sweep_engine`)
makes its metrics equal to ``simulate``'s, so a sweep is a faster way to run many simulations, not a
different model. Cells go to a local process pool, or to a Dask cluster when a scheduler is given.
A finished cell is written to ``DIR/cells/`` at once, so an interrupted sweep resumes where it
stopped.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hilctl.echo import cut, echo
from hilctl.errors import UserError, trial_problems
from hilctl.json_values import json_safe
from hilctl.offline.sweep_engine import batch_metrics, kernel_holds_gil
from hilctl.virtual_env.params import Trial

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The swept axes, in grid order (the last one varies fastest), as the CLI flags name them.
AXES = ("gain", "offset", "delay_ms", "initial_height_m")
_MANIFEST = "sweep.json"
_CELLS_DIR = "cells"
_CHUNKS_PER_JOB = 4
#: Dask schedulers this command can reach by address (``inproc://`` is only in-process).
_DASK_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
#: How often a Dask sweep looks at its scheduler's workers while no chunk finishes.
_DASK_POLL_S = 1.0
#: How long a Dask sweep waits with no worker at all before it gives up (``--worker-timeout-s``).
DEFAULT_WORKER_TIMEOUT_S = 60.0
#: Values on one axis (the thesis's finest grid has 41), and cells in the whole grid (the grid's
#: rows and files are built before any cell runs): checked before either is made.
MAX_AXIS_VALUES = 1_000
MAX_SWEEP_CELLS = 100_000


def parse_values(flag: str, text: str) -> list[float]:
    """``a,b,c`` or ``start:stop:count`` (evenly spaced, both ends included) as a list of floats."""
    text = text.strip()
    if text.count(",") >= MAX_AXIS_VALUES:
        raise UserError(f"{flag}: {text.count(',') + 1} values; the limit is {MAX_AXIS_VALUES} "
                        "per axis (MAX_AXIS_VALUES)")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise UserError(f"{flag} {echo(text)}: expected start:stop:count, e.g. 1:4:4")
        start, stop = (_number(flag, text, p) for p in parts[:2])
        try:
            count = int(parts[2])
        except ValueError:
            count = 0
        if count < 1 or str(count) != parts[2].strip():
            raise UserError(f"{flag} {echo(text)}: count {echo(parts[2])} must be a whole "
                            "number ≥ 1")
        if count > MAX_AXIS_VALUES:
            raise UserError(f"{flag} {echo(text)}: count {count}; the limit is "
                            f"{MAX_AXIS_VALUES} values per axis (MAX_AXIS_VALUES)")
        if count == 1 and start != stop:
            raise UserError(f"{flag} {echo(text)}: a count of 1 needs start = stop")
        values = [float(f"{v:.12g}") for v in np.linspace(start, stop, count)]
    else:
        values = [_number(flag, text, p) for p in text.split(",")]
    repeated = sorted(v for v, n in Counter(values).items() if n > 1)
    if repeated:
        raise UserError(f"{flag} {echo(text)}: repeated value(s) "
                        f"{cut(', '.join(map(repr, repeated)))}")
    return values


def _number(flag: str, text: str, item: str) -> float:
    try:
        value = float(item)
    except ValueError:
        raise UserError(f"{flag} {echo(text)}: {echo(item.strip())} is not a number") from None
    if not math.isfinite(value):
        raise UserError(f"{flag} {echo(text)}: {echo(item.strip())} is not a finite number")
    return value


@dataclass(frozen=True)
class Cell:
    """One grid point; its key names its result file, so a resumed sweep recognises it."""

    gain: float
    offset: float
    delay_ms: float
    initial_height_m: float

    @property
    def key(self) -> str:
        return "_".join(f"{name}={getattr(self, name)!r}" for name in AXES)


@dataclass(frozen=True)
class SweepSpec:
    """The grid and what every cell shares: duration and model overrides."""

    axes: dict[str, list[float]]
    duration_s: float
    overrides: dict[str, object]

    def __post_init__(self) -> None:
        cells = math.prod(len(self.axes[a]) for a in AXES)
        if cells > MAX_SWEEP_CELLS:
            sizes = " × ".join(str(len(self.axes[a])) for a in AXES)
            raise UserError(f"the grid has {cells} cells ({sizes}); the limit is "
                            f"{MAX_SWEEP_CELLS} (MAX_SWEEP_CELLS): split the sweep")

    def cells(self) -> list[Cell]:
        return [Cell(*values) for values in itertools.product(*(self.axes[a] for a in AXES))]

    def trial(self, cell: Cell) -> Trial:
        """The cell's trial, validated; its problems (all) are reported with the cell."""
        trial, problems = trial_problems(
            {**self.overrides, "gain": cell.gain, "offset": cell.offset, "delay_ms": cell.delay_ms},
            cell.initial_height_m, self.duration_s)
        if trial is None:
            where = ", ".join(f"{a} {getattr(cell, a)!r}" for a in AXES)
            raise UserError(f"cell ({where}): " + "\n".join(problems))
        return trial

    def manifest(self) -> dict:
        return {"duration_s": self.duration_s, "overrides": self.overrides}


@dataclass(frozen=True)
class SweepResult:
    rows: list[dict]  # one per cell in grid order: the cell's axes, then its metrics
    skipped: int
    wall_s: float


def run_sweep(spec: SweepSpec, out_dir: str | Path, jobs: int = 1,
              scheduler: str | None = None, progress: bool | None = None,
              worker_timeout_s: float = DEFAULT_WORKER_TIMEOUT_S) -> SweepResult:
    """Run every cell not already in ``out_dir`` and write cells.csv and cells.json there.

    On a Dask ``scheduler``, a sweep that finds no worker for ``worker_timeout_s`` stops with
    an error saying how far it got (finished cells are kept: a rerun resumes).
    """
    start = time.perf_counter()
    out = Path(out_dir)
    if scheduler is not None:
        scheduler = scheduler_address(scheduler)
    if not worker_timeout_s > 0:
        raise UserError(f"--worker-timeout-s {worker_timeout_s:g}: must be > 0")
    cells = spec.cells()
    trials = {c: spec.trial(c) for c in cells}  # validate the whole grid before running any
    cell_dir = _prepare(out, spec)
    todo = [c for c in cells if not (cell_dir / f"{c.key}.json").exists()]
    runner = _dask_runner(scheduler, worker_timeout_s) if scheduler else _pool_runner(jobs)
    chunks = _chunks(todo, max(1, jobs) * _CHUNKS_PER_JOB)
    shown = sys.stderr.isatty() if progress is None else progress  # None: only on a terminal
    with _progress_bar(len(todo), shown) as bar:
        for chunk, metrics in runner([[trials[c] for c in ch] for ch in chunks], chunks):
            for cell, m in zip(chunk, metrics, strict=True):
                _write_json(cell_dir / f"{cell.key}.json", {**asdict(cell), **json_safe(m)})
            bar.update(len(chunk))
    rows = [json.loads((cell_dir / f"{c.key}.json").read_text()) for c in cells]
    _write_tables(out, rows)
    return SweepResult(rows, len(cells) - len(todo), time.perf_counter() - start)


def _prepare(out: Path, spec: SweepSpec) -> Path:
    """Create ``out``, or check that the sweep already in it was run with the same settings."""
    manifest = out / _MANIFEST
    if manifest.exists():
        before = json.loads(manifest.read_text())
        if before != spec.manifest():
            raise UserError(
                f"--out {out}: holds a sweep with {json.dumps(before)}, not "
                f"{json.dumps(spec.manifest())}; use another directory to keep both")
    else:
        out.mkdir(parents=True, exist_ok=True)
        _write_json(manifest, spec.manifest())
    (out / _CELLS_DIR).mkdir(exist_ok=True)
    return out / _CELLS_DIR


class _NoBar:
    def update(self, n: int) -> None:
        pass


def _progress_bar(total: int, shown: bool) -> contextlib.AbstractContextManager:
    """tqdm's bar on stderr; where none is shown, tqdm is not even imported (a sweep's start
    is part of its time)."""
    if not shown:
        return contextlib.nullcontext(_NoBar())
    from tqdm import tqdm

    return tqdm(total=total, desc="sweep", unit="cell", file=sys.stderr, dynamic_ncols=True)


def _chunks(cells: list[Cell], n: int) -> list[list[Cell]]:
    size = max(1, math.ceil(len(cells) / n))
    return [cells[i:i + size] for i in range(0, len(cells), size)]


Runner = Callable[[list[list[Trial]], list[list[Cell]]], Iterator[tuple[list[Cell], list[dict]]]]


def _pool_runner(jobs: int) -> Runner:
    """In this process for one job. Else threads when the kernel is compiled (built ahead of
    time, or numba's JIT): it runs without the GIL, so threads share the loaded kernel and
    start at no cost, where a process pool's workers took longer to start than a 5 × 5 grid
    takes to run. Interpreted, the kernel holds the GIL: a process pool, forked so the workers
    inherit what is imported."""
    if jobs < 1:
        raise UserError(f"--jobs {jobs}: must be a whole number ≥ 1")

    def run(work: list[list[Trial]], chunks: list[list[Cell]]):
        if jobs == 1 or len(work) <= 1:
            for trials, chunk in zip(work, chunks, strict=True):
                yield chunk, batch_metrics(trials)
            return
        workers = min(jobs, len(work))
        pool: Executor
        if not kernel_holds_gil():  # loads the kernel once, before the workers start
            pool = ThreadPoolExecutor(max_workers=workers)
        else:
            import multiprocessing  # neither is imported for threads
            from concurrent.futures import ProcessPoolExecutor

            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
        with pool:
            yield from _as_completed({pool.submit(batch_metrics, t): c
                                      for t, c in zip(work, chunks, strict=True)})

    return run


def _as_completed(pending: dict) -> Iterator[tuple[list[Cell], list[dict]]]:
    while pending:
        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        for future in done:
            yield pending.pop(future), future.result()


def scheduler_address(text: str) -> str:
    """``[tcp://]HOST:PORT`` checked before Dask is asked (it raises a bare ValueError on a bad
    port), as the URL Dask takes."""
    scheme, sep, rest = text.strip().rpartition("://")
    scheme = scheme if sep else "tcp"
    host, colon, port = rest.rpartition(":")
    if scheme not in _DASK_SCHEMES:
        raise UserError(f"--scheduler {echo(text)}: unknown protocol {scheme!r}; allowed "
                        f"{', '.join(_DASK_SCHEMES)} (e.g. tcp://127.0.0.1:8786)")
    if not (colon and host and port.isdigit() and 1 <= int(port) <= 65535):
        raise UserError(f"--scheduler {echo(text)}: expected [tcp://]HOST:PORT with PORT a whole "
                        "number in [1, 65535], e.g. tcp://127.0.0.1:8786")
    return f"{scheme}://{host}:{int(port)}"


def _dask_runner(address: str, worker_timeout_s: float) -> Runner:
    """Chunks as Dask tasks; the workers need hilctl installed (and numba for speed)."""
    try:
        from dask.distributed import Client, KilledWorker
    except ImportError:
        raise UserError(f"--scheduler {address}: needs Dask; install the extra with "
                        "`pip install 'hilctl[dask]'`") from None

    def run(work: list[list[Trial]], chunks: list[list[Cell]]):
        try:
            client = Client(address, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise UserError(f"--scheduler {address}: cannot connect ({exc})") from None
        with client:
            futures = client.map(batch_metrics, work, pure=False)
            index = {f.key: c for f, c in zip(futures, chunks, strict=True)}
            for future in _dask_completed(client, futures, address, worker_timeout_s):
                try:
                    yield index[future.key], future.result()
                except KilledWorker as exc:
                    raise UserError(f"--scheduler {address}: workers died running a chunk "
                                    f"({exc}); finished cells are kept: run the sweep again "
                                    "to resume") from None

    return run


def _dask_completed(client, futures: list, address: str, worker_timeout_s: float) -> Iterator:
    """Futures as they finish; a :class:`UserError` once the cluster has had no worker for
    ``worker_timeout_s``: Dask would keep the tasks queued, and the sweep waiting, forever."""
    from dask.distributed import wait

    pending = set(futures)
    workerless_s = 0.0
    while pending:
        try:
            done = wait(pending, timeout=_DASK_POLL_S, return_when="FIRST_COMPLETED").done
        except TimeoutError:
            done = set()
        if done or client.scheduler_info().get("workers"):
            workerless_s = 0.0
        else:
            workerless_s += _DASK_POLL_S
            if workerless_s >= worker_timeout_s:
                finished = len(futures) - len(pending)
                raise UserError(
                    f"--scheduler {address}: no Dask worker for {workerless_s:g} s "
                    f"(--worker-timeout-s); {finished} of {len(futures)} chunks finished and "
                    "kept; start workers and run the sweep again to resume")
        pending -= done
        yield from done


def _write_json(path: Path, value: object) -> None:
    """Write-then-rename, so a killed sweep never leaves a half-written cell behind."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=1))
    os.replace(tmp, path)


def _write_tables(out: Path, rows: Sequence[dict]) -> None:
    _write_json(out / "cells.json", list(rows))
    flat = [flatten(r) for r in rows]
    with (out / "cells.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(flat[0]) if flat else list(AXES))
        writer.writeheader()
        writer.writerows(flat)


def flatten(row: dict) -> dict:
    """A CSV row: ``work_loop`` fields as ``work_loop.NAME``, the apex list as JSON text."""
    flat: dict = {}
    for name, value in row.items():
        if isinstance(value, dict):
            flat.update({f"{name}.{k}": v for k, v in value.items()})
        elif isinstance(value, list):
            flat[name] = json.dumps(value)
        else:
            flat[name] = value
    return flat


def grid_table(rows: Iterable[dict], x: str, y: str, value: str, **fixed: float
               ) -> tuple[list[float], list[float], np.ndarray]:
    """``value`` on the x × y grid at the given fixed axes (NaN where missing or undefined)."""
    chosen = [r for r in rows if all(r[k] == v for k, v in fixed.items())]
    xs = sorted({r[x] for r in chosen})
    ys = sorted({r[y] for r in chosen})
    z = np.full((len(ys), len(xs)), np.nan)
    for r in chosen:
        v = r[value]
        z[ys.index(r[y]), xs.index(r[x])] = np.nan if v is None else v
    return xs, ys, z


def sweep_figures(rows: Sequence[dict], spec: SweepSpec) -> Iterator[tuple[str, Figure]]:
    """(file name, figure): apex contours over gain × offset (Figs 4-4/4-5/D-4) for every delay
    and initial height, delay curves (D-1–D-3) when several delays were swept, and convergence
    from the initial heights (Fig 4-9) when several were."""
    from hilctl.analysis import plots  # matplotlib: only a sweep that draws pays for its import

    gains, offsets = spec.axes["gain"], spec.axes["offset"]
    delays, heights = spec.axes["delay_ms"], spec.axes["initial_height_m"]
    if len(gains) > 1 and len(offsets) > 1:
        for d, h in itertools.product(delays, heights):
            xs, ys, z = grid_table(rows, "gain", "offset", "steady_apex_m",
                                   delay_ms=d, initial_height_m=h)
            *_, fell = grid_table(rows, "gain", "offset", "collapsed",
                                  delay_ms=d, initial_height_m=h)
            yield (f"apex_contour_delay{d:g}ms_h{h:g}m.png",
                   plots.apex_contour_figure(xs, ys, z, f"Steady apex, delay {d:g} ms, "
                                             f"from {h:g} m", collapsed=fell))
    if len(delays) > 1:
        for o, h in itertools.product(offsets, heights):
            curves = {f"G_n {g:g}": [_pick(rows, g, o, d, h)["steady_apex_m"] for d in delays]
                      for g in gains}
            yield (f"delay_curves_offset{o:g}_h{h:g}m.png",
                   plots.delay_curves_figure(delays, curves,
                                             f"Steady apex against delay, offset {o:g}"))
    if len(heights) > 1:
        y_land = spec.trial(spec.cells()[0]).params.landing_height_m
        for g, o, d in itertools.product(gains, offsets, delays):
            runs = [(f"from {h:g} m", [h - y_land, *_pick(rows, g, o, d, h)["apex_heights_m"]])
                    for h in heights]
            yield (f"convergence_gain{g:g}_offset{o:g}_delay{d:g}ms.png",
                   plots.convergence_figure(runs))


def _pick(rows: Sequence[dict], g: float, o: float, d: float, h: float) -> dict:
    want = {"gain": g, "offset": o, "delay_ms": d, "initial_height_m": h}
    return next(r for r in rows if all(r[k] == v for k, v in want.items()))
