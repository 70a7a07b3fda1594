"""``sungate cloud reindex``: rebuild the decoded store from the MCAP copies (the truth).

Clears the store, then decodes every segment file under ``--data`` to its end with the
same decoder the receiver's worker uses. It takes the decoder lock without waiting: a
running receiver on the same directory is refused, not raced.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from cloud.alerts import AlertConfig
from cloud.decode_worker import Decoder, Job, take_lock
from gateway.core.errors import ConfigError
from gateway.uplink.protocol import ID_RE, SEGMENT_RE

log = logging.getLogger(__name__)


@dataclass
class ReindexReport:
    """What a reindex decoded."""

    segments: int = 0
    records: int = 0
    bad_messages: int = 0
    skipped_chunks: int = 0
    stopped: int = 0  # segments whose decoding stopped at garbled bytes

    def to_json_obj(self) -> dict[str, int]:
        """For the command's JSON line."""
        return {"segments": self.segments, "records": self.records,
                "bad_messages": self.bad_messages, "skipped_chunks": self.skipped_chunks,
                "stopped": self.stopped}


def segment_files(data_dir: Path) -> list[tuple[str, str, Path]]:
    """(vehicle, segment key, path) of every segment file under ``data_dir``."""
    out = []
    for path in sorted(Path(data_dir).glob("*/*/seg-*.mcap")):
        vehicle = path.parent.parent.name
        key = f"{path.parent.name}/{path.name}"
        if ID_RE.fullmatch(vehicle) and SEGMENT_RE.fullmatch(key) and path.is_file():
            out.append((vehicle, key, path))
    return out


def reindex(data_dir: Path, alerts: AlertConfig | None) -> ReindexReport:
    """Clear the decoded store under ``data_dir`` and decode every segment again."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConfigError(f"{data_dir}: no such directory")
    try:
        lock = take_lock(data_dir)
    except BlockingIOError:
        raise ConfigError(f"{data_dir}: a receiver is decoding here; stop it first") from None
    report = ReindexReport()
    try:
        decoder = Decoder(data_dir, alerts)
        try:
            decoder.store.clear()
            decoder = Decoder(data_dir, alerts, decoder.store)  # no alerts restored
            for vehicle, key, path in segment_files(data_dir):
                result = decoder.run(Job(vehicle, key, path.stat().st_size))
                report.segments += 1
                report.records += result.records
                report.bad_messages += result.bad_messages
                report.skipped_chunks += result.skipped_chunks
                report.stopped += result.error is not None
                log.info("%s %s: %d records", vehicle, key, result.records)
        finally:
            decoder.close()
    finally:
        lock.close()
    return report
