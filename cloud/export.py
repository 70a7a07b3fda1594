"""``sungate cloud export``: the cloud's copy of a vehicle laid out as the car's log.

``OUT/<vehicle>/<session>/seg-NNNNNN.mcap``, so every log tool (``log info``, ``twin
replay``, ``report``, Foxglove) reads it as it reads the car's. A segment the car sealed
and the cloud verified is byte-identical to the car's; one still shipping is exported as
far as the cloud holds it (a torn segment, which the readers handle). Files are written
through a temporary name and renamed, so an interrupted export leaves no half file.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cloud.catalog import CATALOG_NAME, Catalog
from gateway.core.errors import ConfigError
from gateway.uplink.protocol import check_id


@dataclass
class ExportReport:
    """What an export wrote."""

    vehicle: str
    out_dir: str
    segments: list[dict[str, Any]] = field(default_factory=list)

    def to_json_obj(self) -> dict[str, Any]:
        """For the command's JSON line."""
        return {"vehicle": self.vehicle, "out": self.out_dir,
                "segments": len(self.segments),
                "bytes": sum(s["length"] for s in self.segments),
                "sealed": sum(1 for s in self.segments if s["sealed"]),
                "files": self.segments}


def export(data_dir: Path, vehicle: str, out_dir: Path) -> ExportReport:
    """Copy every segment of ``vehicle`` under ``data_dir`` to ``out_dir``."""
    try:
        check_id(vehicle, "vehicle id")
    except Exception as exc:
        raise ConfigError(str(exc)) from None
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if not (data_dir / CATALOG_NAME).is_file():
        raise ConfigError(f"{data_dir}: not a receiver's --data (no {CATALOG_NAME})")
    catalog = Catalog(data_dir)
    try:
        if not catalog.vehicle_known(vehicle):
            raise ConfigError(f"{data_dir}: no vehicle {vehicle!r} in the catalog")
        rows = catalog.segments(vehicle)
    finally:
        catalog.close()
    report = ExportReport(vehicle, str(out_dir))
    for row in rows:
        key = row["segment"]
        src = data_dir / vehicle / key
        if not src.is_file():
            continue
        dest = out_dir / vehicle / key
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".part")
        with open(src, "rb") as f, open(tmp, "wb") as g:
            shutil.copyfileobj(f, g, 1 << 20)
            g.flush()
            os.fsync(g.fileno())
        os.replace(tmp, dest)
        report.segments.append({"segment": key, "length": dest.stat().st_size,
                                "sealed": bool(row["complete"]), "sha256": row["sha256"]})
    return report
