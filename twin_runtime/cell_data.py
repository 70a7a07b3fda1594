"""Reader of single-cell lab data in the Panasonic 18650PF CSV format (shared/data/battery).

Columns ``time_s,current_a,voltage_v,temperature_c,discharged_ah,soc_cc`` with the current
positive on discharge; every file starts at full charge. This is the one module of the
battery-on-real-cells work that does I/O; bad files raise :class:`CellDataError` naming the
file and, where it helps, the line.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLUMNS: tuple[str, ...] = ("time_s", "current_a", "voltage_v", "temperature_c",
                            "discharged_ah", "soc_cc")
REQUIRED: tuple[str, ...] = COLUMNS[:5]  # soc_cc is derived; recomputed from discharged_ah


class CellDataError(ValueError):
    """A cell-data CSV is missing, empty or malformed; the message names the file."""


@dataclass(frozen=True, slots=True, eq=False)
class CellRecord:
    """One lab test of one cell: time, current (discharge +), voltage, temperature, Ah."""

    name: str
    t_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    temperature_c: np.ndarray
    discharged_ah: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def mean_temperature_c(self) -> float:
        """Mean cell temperature over the test."""
        return float(np.mean(self.temperature_c))

    def head(self, n: int) -> CellRecord:
        """The first ``n`` rows (a time-ordered training part)."""
        return self.slice(0, n)

    def slice(self, start: int, stop: int) -> CellRecord:
        """Rows ``start:stop`` (time order kept)."""
        s = slice(start, stop)
        return CellRecord(self.name, self.t_s[s], self.current_a[s], self.voltage_v[s],
                          self.temperature_c[s], self.discharged_ah[s])


def read_cell_csv(path: str | Path) -> CellRecord:
    """Read one 18650PF-format CSV; :class:`CellDataError` on a missing/empty/bad file."""
    p = Path(path)
    if not p.is_file():
        raise CellDataError(f"{p}: no such file")
    try:
        with p.open(newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise CellDataError(f"{p}: empty file (expected a header line "
                                    f"{','.join(COLUMNS)})")
            names = [h.strip() for h in header]
            missing = [c for c in REQUIRED if c not in names]
            if missing:
                raise CellDataError(f"{p}: line 1: missing column(s) {', '.join(missing)} "
                                    f"(expected {','.join(COLUMNS)})")
            idx = [names.index(c) for c in REQUIRED]
            rows: list[list[float]] = []
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not f.strip() for f in row):
                    continue
                try:
                    rows.append([float(row[k]) for k in idx])
                except (IndexError, ValueError):
                    raise CellDataError(f"{p}: line {lineno}: expected {len(names)} numeric "
                                        f"fields, got {row[:len(names)]!r}") from None
    except UnicodeDecodeError:
        raise CellDataError(f"{p}: not a text CSV file") from None
    except OSError as exc:
        raise CellDataError(f"{p}: {exc.strerror or exc}") from None
    if len(rows) < 2:
        raise CellDataError(f"{p}: {len(rows)} data row(s); need at least 2")
    a = np.asarray(rows, float)
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0]) + 2
        raise CellDataError(f"{p}: line {bad}: non-finite value")
    if np.any(np.diff(a[:, 0]) <= 0):
        bad = int(np.flatnonzero(np.diff(a[:, 0]) <= 0)[0]) + 3
        raise CellDataError(f"{p}: line {bad}: time_s does not increase")
    return CellRecord(p.name, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
