"""The receive buffer a sliding-window framer keeps between reads (WIT packets, DAQ
stream frames): unconsumed bytes, their stream offset and what was skipped."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class FrameBuffer:
    """Base of a bytes-in, frames-out decoder: subclasses append to ``_buf`` in ``feed``,
    consume from its front, and count the bytes they drop in ``skipped_bytes``."""

    skipped_bytes: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _offset: int = 0  # stream offset of _buf[0]

    def flush(self) -> int:
        """End of input: discard the incomplete tail; return how many bytes it held."""
        n = len(self._buf)
        self.skipped_bytes += n
        self._offset += n
        self._buf.clear()
        return n

    @property
    def buffered(self) -> int:
        """Bytes waiting for the rest of a frame."""
        return len(self._buf)
