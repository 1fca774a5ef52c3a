"""Reader for Aurora Scientific DMC ``.ddf`` data files (text format, DMC v5.x).

The layout follows what Aurora's Dynamic Muscle Control software writes and what rOpenSci's
workloopR ``read_ddf`` accepts, so that our numbers can be checked against theirs:

- a first line ``DMCv5.3 Data File`` and header lines (``Key: value``) up to ``Calibration Data:``;
- a tab-separated calibration table (rows Channel, Units, Scale (units/V), Offset (volts), TADs)
  up to ``Test Comments:``;
- ``Protocol Array:``, one empty line, then one tab-separated step per line
  (wait s, action, port, comma-separated parameters) up to an empty line;
- ``Test Data in Volts:``, one empty line, a header row and one row of volts per sample.

Engineering units are ``(volts + offset) * scale`` per channel, as workloopR computes them; the
``Stim`` column is a TTL flag and stays as recorded. Sample *i* (0-based) is at ``(i + 1) / fs``
seconds, again as in workloopR, so that times of peaks agree with the published figures.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilctl.errors import UserError
from hilctl.input_files import MAX_DDF_BYTES, InputFileError, read_input

#: Channels that carry the muscle's length change and force (workloopR's columns 2 and 3).
POSITION_CHANNEL = "AI0"
FORCE_CHANNEL = "AI1"

#: First stimulator action of the protocol -> kind of experiment (as workloopR decides it).
EXPERIMENT_BY_ACTION = {
    "Stimulus-Train": "workloop",
    "Stimulus-Twitch": "twitch",
    "Stimulus-Tetanus": "tetanus",
}

#: Names of the comma-separated stimulator parameters for each kind of experiment.
STIMULUS_FIELDS = {
    "workloop": ("offset_s", "frequency_hz", "width_ms", "pulses", "cycle_frequency_hz"),
    "twitch": ("offset_s", "width_ms"),
    "tetanus": ("offset_s", "frequency_hz", "width_ms", "length_s"),
}
#: Parameters of the ``Sine Wave`` length-out step of a work loop.
SINE_FIELDS = ("frequency_hz", "amplitude_mm", "total_cycles")

_CALIBRATION_ROWS = {
    "Channel": "channel",
    "Units": "units",
    "Scale": "scale",
    "Offset": "offset",
    "TADs": "tads",
}


@dataclass(frozen=True)
class ChannelCalibration:
    """One analogue channel of the calibration table: engineering value = (V + offset) * scale."""

    name: str
    units: str
    scale_units_per_v: float
    offset_v: float
    tads: float

    def to_units(self, volts: np.ndarray) -> np.ndarray:
        return (volts + self.offset_v) * self.scale_units_per_v


@dataclass(frozen=True)
class ProtocolStep:
    """One row of the protocol array; ``parameters`` are the comma-separated numbers it carries."""

    wait_s: float
    action: str
    port: str
    parameters: tuple[float, ...]


@dataclass(frozen=True)
class DdfRecording:
    """A whole ``.ddf`` file, converted to engineering units.

    ``channels`` maps each calibrated channel name (AI0 ... AO1) to its samples in the units of
    the calibration table; ``stim`` is the TTL column as recorded.
    """

    path: Path
    version: str
    header: dict[str, str]
    sample_rate_hz: float
    calibration: tuple[ChannelCalibration, ...]
    protocol: tuple[ProtocolStep, ...]
    comments: str
    experiment: str
    channels: dict[str, np.ndarray]
    stim: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.stim.size)

    @property
    def time_s(self) -> np.ndarray:
        return np.arange(1, self.n_samples + 1) / self.sample_rate_hz

    @property
    def position_mm(self) -> np.ndarray:
        return self.channels[POSITION_CHANNEL]

    @property
    def force_mn(self) -> np.ndarray:
        return self.channels[FORCE_CHANNEL]

    def calibration_of(self, name: str) -> ChannelCalibration:
        return {c.name: c for c in self.calibration}[name]

    def stimulus(self) -> dict[str, float]:
        """Stimulator parameters of the first stimulator step, named by experiment kind."""
        step = next(s for s in self.protocol if "Stim" in s.action)
        return _named(STIMULUS_FIELDS[self.experiment], step, self.path)

    def stimulus_pulses(self) -> int:
        stim = self.stimulus()
        if self.experiment == "twitch":
            return 1
        if self.experiment == "tetanus":
            return math.floor(stim["frequency_hz"] * stim["length_s"])
        return int(stim["pulses"])

    def sine_wave(self) -> dict[str, float]:
        """Length-out sine parameters of a work loop (frequency, amplitude, number of cycles)."""
        step = next((s for s in self.protocol if "Sine" in s.action), None)
        if step is None:
            raise UserError(f"{self.path}: protocol has no 'Sine Wave' step; "
                            f"experiment is {self.experiment}, not a work loop")
        return _named(SINE_FIELDS, step, self.path)


def _named(fields: tuple[str, ...], step: ProtocolStep, path: Path) -> dict[str, float]:
    if len(step.parameters) != len(fields):
        raise UserError(f"{path}: protocol step {step.action!r} has {len(step.parameters)} "
                        f"parameters {list(step.parameters)}; expected {len(fields)} "
                        f"({', '.join(fields)})")
    return dict(zip(fields, step.parameters, strict=True))


class _Lines:
    """Line cursor that turns a premature end of file into a message naming the missing section."""

    def __init__(self, text: str, path: Path) -> None:
        self._lines = text.splitlines()
        self._next = 0
        self._path = path

    def take(self, section: str) -> str:
        if self._next >= len(self._lines):
            raise UserError(f"{self._path}: file ends before the {section} section; "
                            f"not a complete DMC data file")
        line = self._lines[self._next]
        self._next += 1
        return line

    def until(self, marker: str, section: str) -> list[str]:
        """Lines before the next one containing ``marker`` (which is consumed)."""
        taken = []
        while marker not in (line := self.take(section)):
            taken.append(line)
        return taken

    def rest(self) -> list[tuple[int, str]]:
        """The lines left, each with its 1-based line number in the file."""
        rest = list(enumerate(self._lines[self._next:], start=self._next + 1))
        self._next = len(self._lines)
        return rest


def read_ddf(path: str | Path) -> DdfRecording:
    """Parse a ``.ddf`` file; any structural problem is a :class:`UserError` naming the file."""
    path = Path(path)
    try:
        text = read_input(path, ".ddf file", MAX_DDF_BYTES).decode("latin-1")
    except InputFileError as exc:
        raise UserError(str(exc)) from None
    lines = _Lines(text, path)

    version = lines.take("first line").strip()
    if not re.search(r"DMC.*Data File", version):
        raise UserError(f"{path}: first line is {version[:40]!r}; expected 'DMCv5.x Data File' "
                        f"(not an Aurora Scientific DMC data file)")
    header = _parse_header(lines.until("Calibration Data", "calibration"), path)
    sample_rate_hz = _sample_rate(header, path)
    calibration = _parse_calibration(lines.until("Comments", "test comments"), path)
    comment_lines = []
    while "Protocol" not in (line := lines.take("protocol array")):
        comment_lines.append(line)
    lines.take("protocol array")  # the empty line after the title
    protocol_lines = []
    while (line := lines.take("protocol array")) != "":
        protocol_lines.append(line)
    protocol = tuple(_parse_protocol_step(line, path) for line in protocol_lines)
    lines.until("Test Data", "test data")
    lines.take("test data")  # the empty line after the title
    channels, stim = _parse_data(lines.rest(), calibration, path)
    return DdfRecording(
        path=path,
        version=version,
        header=header,
        sample_rate_hz=sample_rate_hz,
        calibration=calibration,
        protocol=protocol,
        comments="\n".join(comment_lines).strip(),
        experiment=_experiment(protocol, path),
        channels=channels,
        stim=stim,
    )


def _parse_header(lines: list[str], path: Path) -> dict[str, str]:
    header = {}
    for line in lines:
        key, sep, value = line.partition(":")
        if not sep:
            raise UserError(f"{path}: header line {line!r} is not 'key: value'")
        header[key.strip()] = value.strip()
    return header


def _sample_rate(header: dict[str, str], path: Path) -> float:
    raw = header.get("Sample Frequency (Hz)")
    if raw is None:
        raise UserError(f"{path}: header has no 'Sample Frequency (Hz)' line")
    try:
        rate = float(raw)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise UserError(f"{path}: Sample Frequency (Hz) is {raw!r}; expected a number > 0")
    return rate


def _parse_calibration(lines: list[str], path: Path) -> tuple[ChannelCalibration, ...]:
    rows: dict[str, list[str]] = {}
    for line in lines:
        cells = line.split("\t")
        label = cells[0].split(" ")[0]
        if label in _CALIBRATION_ROWS:
            rows[_CALIBRATION_ROWS[label]] = cells[1:]
    missing = [label for label, key in _CALIBRATION_ROWS.items() if key not in rows]
    if missing:
        raise UserError(f"{path}: calibration table lacks row(s) {', '.join(missing)}")
    names = [n.strip() for n in rows["channel"] if n.strip()]
    absent = [n for n in (POSITION_CHANNEL, FORCE_CHANNEL) if n not in names]
    if absent:
        raise UserError(f"{path}: calibration table has no channel {', '.join(absent)} "
                        f"(position AI0 and force AI1 are required); channels are {names}")
    channels = []
    for i, name in enumerate(names):
        def cell(key: str, i: int = i, name: str = name) -> str:
            values = rows[key]
            return values[i].strip() if i < len(values) else ""

        numbers = {}
        for key in ("scale", "offset", "tads"):
            try:
                numbers[key] = float(cell(key))
            except ValueError:
                numbers[key] = math.nan
            if not math.isfinite(numbers[key]):
                raise UserError(f"{path}: calibration {key} of channel {name} is "
                                f"{cell(key)!r}; expected a finite number")
        channels.append(ChannelCalibration(name=name, units=cell("units"),
                                           scale_units_per_v=numbers["scale"],
                                           offset_v=numbers["offset"], tads=numbers["tads"]))
    return tuple(channels)


def _parse_protocol_step(line: str, path: Path) -> ProtocolStep:
    cells = [*line.split("\t"), "", "", ""]
    try:
        wait_s = float(cells[0])
        parameters = tuple(float(p) for p in cells[3].split(",") if p.strip())
    except ValueError:
        raise UserError(f"{path}: protocol step {line.strip()!r} is not "
                        f"'wait_s<TAB>action<TAB>port<TAB>n,n,...'") from None
    if not all(math.isfinite(v) for v in (wait_s, *parameters)):
        raise UserError(f"{path}: protocol step {line.strip()!r} has a non-finite number; "
                        f"expected finite wait_s and parameters")
    return ProtocolStep(wait_s=wait_s, action=cells[1].strip(), port=cells[2].strip(),
                        parameters=parameters)


def _experiment(protocol: tuple[ProtocolStep, ...], path: Path) -> str:
    action = next((s.action for s in protocol if "Stim" in s.action), None)
    if action not in EXPERIMENT_BY_ACTION:
        raise UserError(f"{path}: stimulator action is {action!r}; expected one of "
                        f"{', '.join(EXPERIMENT_BY_ACTION)} (work loop, twitch, tetanus)")
    return EXPERIMENT_BY_ACTION[action]


def _parse_data(lines: list[tuple[int, str]], calibration: tuple[ChannelCalibration, ...],
                path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``lines``: (line number, text) of the data section, its column header first."""
    if not lines:
        raise UserError(f"{path}: test data section has no column header")
    columns = [c.strip() for c in lines[0][1].split("\t")]
    required = [c.name for c in calibration] + ["Stim"]
    absent = [name for name in required if name not in columns]
    if absent:
        raise UserError(f"{path}: test data lacks column(s) {', '.join(absent)}; "
                        f"header is {columns}")
    rows = [(number, line) for number, line in lines[1:] if line.strip()]
    try:
        table = np.loadtxt(io.StringIO("\n".join(line for _, line in rows)), delimiter="\t",
                           ndmin=2, usecols=[columns.index(name) for name in required])
    except ValueError as exc:
        raise UserError(f"{path}: test data is not numeric ({exc})") from None
    if table.shape[0] == 0:
        raise UserError(f"{path}: test data has no samples")
    _require_finite(table, required, [number for number, _ in rows], path)
    channels = {c.name: c.to_units(table[:, i]) for i, c in enumerate(calibration)}
    return channels, table[:, -1]


def _require_finite(table: np.ndarray, names: list[str], line_numbers: list[int],
                    path: Path) -> None:
    """NaN and infinities parse as numbers but break every analysis: name the first one."""
    bad = np.argwhere(~np.isfinite(table))
    if bad.size == 0:
        return
    row, column = bad[0]
    more = f" (and {len(bad) - 1} more non-finite cells)" if len(bad) > 1 else ""
    raise UserError(f"{path}: test data line {line_numbers[row]} (sample row {row + 1}), "
                    f"column {names[column]} is {float(table[row, column])!r}; expected a finite "
                    f"number of volts{more}")
