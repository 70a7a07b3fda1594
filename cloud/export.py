"""``sungate cloud export``: the cloud's copy of a vehicle laid out as the car's log.

``OUT/<vehicle>/<session>/seg-NNNNNN.mcap``, so every log tool (``log info``, ``twin
replay``, ``report``, Foxglove) reads it as it reads the car's. A segment the car sealed
and the cloud verified is byte-identical to the car's; one still shipping is exported as
far as the cloud holds it (a torn segment, which the readers handle). Files are written
through a temporary name and renamed, so an interrupted export leaves no half file.
A fleet's copy (``--db``/``--nats``) is read from JetStream: the catalog in PostgreSQL
names the segments, the stream and object store hold their bytes.
"""

from __future__ import annotations

import asyncio
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cloud.catalog import CATALOG_NAME, Catalog, CatalogStore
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
    _check_vehicle(vehicle)
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if not (data_dir / CATALOG_NAME).is_file():
        raise ConfigError(f"{data_dir}: not a receiver's --data (no {CATALOG_NAME})")
    rows = _segment_rows(Catalog(data_dir), vehicle, f"{data_dir}: no vehicle {vehicle!r} "
                         "in the catalog")
    report = ExportReport(vehicle, str(out_dir))
    for row in rows:
        key = row["segment"]
        src = data_dir / vehicle / key
        if not src.is_file():
            continue
        with open(src, "rb") as f:
            _write(out_dir / vehicle / key, lambda g, f=f: shutil.copyfileobj(f, g, 1 << 20))
        _note(report, row, out_dir / vehicle / key)
    return report


def _check_vehicle(vehicle: str) -> None:
    """A bad vehicle id is the user's error (ConfigError), said before any I/O."""
    try:
        check_id(vehicle, "vehicle id")
    except Exception as exc:
        raise ConfigError(str(exc)) from None


def _segment_rows(catalog: CatalogStore, vehicle: str, unknown: str) -> list[dict[str, Any]]:
    """``vehicle``'s segment rows from ``catalog`` (closed after); ``unknown`` if none."""
    try:
        if not catalog.vehicle_known(vehicle):
            raise ConfigError(unknown)
        return catalog.segments(vehicle)
    finally:
        catalog.close()


def _write(dest: Path, fill: Any) -> None:
    """``dest`` written through a ``.part`` file, fsynced, renamed into place."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".part")
    with open(tmp, "wb") as g:
        fill(g)
        g.flush()
        os.fsync(g.fileno())
    os.replace(tmp, dest)


def _note(report: ExportReport, row: dict[str, Any], dest: Path) -> None:
    report.segments.append({"segment": row["segment"], "length": dest.stat().st_size,
                            "sealed": bool(row["complete"]), "sha256": row["sha256"]})


def export_fleet(db_url: str, nats_url: str, vehicle: str, out_dir: Path) -> ExportReport:
    """Copy every segment of ``vehicle`` from a fleet (PostgreSQL + JetStream)."""
    from cloud.catalog_pg import PgCatalog
    from cloud.segments_js import JetStreamSegments, connect

    _check_vehicle(vehicle)
    rows = _segment_rows(PgCatalog(db_url), vehicle,
                         f"no vehicle {vehicle!r} in the fleet's catalog")
    out_dir = Path(out_dir)
    report = ExportReport(vehicle, str(out_dir))

    async def copy() -> None:
        nc = await connect(nats_url, name="sungate-export")
        try:
            segs = JetStreamSegments(nc).vehicle(vehicle)
            for row in rows:
                data = await segs.read(row["segment"])
                if not data:
                    continue
                dest = out_dir / vehicle / row["segment"]
                await asyncio.to_thread(_write, dest, lambda g, d=data: g.write(d))
                _note(report, row, dest)
        finally:
            await nc.close()
    asyncio.run(copy())
    return report
