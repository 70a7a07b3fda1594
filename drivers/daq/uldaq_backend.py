"""The ``uldaq`` backend: Measurement Computing's Linux library (USB-2408, USB-2416, ...).

Needs the optional extra ``sungate[mcc]`` (the PyPI ``uldaq`` wrapper) and libuldaq
installed; the module is imported only when a car configures this backend. The scan runs
continuously (``ScanOption.CONTINUOUS``) into a ring buffer of ``buffer_s`` seconds made
by ``create_float_buffer``; each read polls ``get_scan_status`` and copies the whole
blocks the library has written since. ``a_in_scan`` returns the actual rate. A
``ULException`` with ``ULError.OVERRUN`` (C: ``ERR_OVERRUN``, 18) becomes
:class:`DaqOverrun`; ``DEAD_DEV`` (8) and ``DEV_NOT_CONNECTED`` (7) become
:class:`DaqDisconnected`; a ring that the library lapped is a host overrun.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np

from drivers.daq.api import (
    BackendOptions,
    Block,
    DaqBackend,
    DaqDisconnected,
    DaqOverrun,
    DeviceInfo,
    ScanConfig,
    ScanStart,
    ScanStatus,
)
from gateway.core.errors import DeviceError

log = logging.getLogger(__name__)

#: sungate range name → uldaq ``Range`` member.
RANGE_NAMES = {"BIP10V": "BIP10VOLTS", "BIP5V": "BIP5VOLTS", "BIP2PT5V": "BIP2PT5VOLTS",
               "BIP1V": "BIP1VOLTS", "UNI10V": "UNI10VOLTS", "UNI5V": "UNI5VOLTS"}
MODE_NAMES = {"SE": "SINGLE_ENDED", "DIFF": "DIFFERENTIAL"}
DISCONNECTED_ERRORS = ("DEAD_DEV", "DEV_NOT_CONNECTED", "DEV_NOT_FOUND",
                       "NO_CONNECTION_ESTABLISHED")


class UldaqBackend(DaqBackend):
    """One MCC device through uldaq; ``device`` picks it by product name or unique id."""

    name = "uldaq"

    def __init__(self, device: str = "", *, module: ModuleType | Any | None = None,
                 buffer_s: float = 10.0, poll_s: float = 0.01,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.device = device
        self._module = module
        self.buffer_s = buffer_s
        self.poll_s = poll_s
        self._sleep = sleep
        self._dev: Any = None
        self._ai: Any = None
        self._buf: Any = None
        self._ring: np.ndarray | None = None
        self._ring_scans = 0
        self._taken = 0
        self._per_block = 1
        self._run = 0

    @classmethod
    def from_options(cls, options: BackendOptions) -> UldaqBackend:
        """From the driver's options (``device``; tests pass a fake as ``extra["module"]``)."""
        return cls(options.device, module=options.extra.get("module"))

    def _ul(self) -> Any:
        if self._module is None:
            try:
                self._module = importlib.import_module("uldaq")
            except ImportError as exc:
                raise DeviceError("the uldaq backend needs MCC's library: pip install "
                                  f"'sungate[mcc]' and libuldaq ({exc})") from None
        return self._module

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Call into uldaq, mapping its errors to the acquisition API's."""
        ul = self._ul()
        try:
            return fn(*args)
        except ul.ULException as exc:
            raise self._error(exc) from None

    def _error(self, exc: Any) -> DeviceError:
        ul = self._ul()
        code = int(exc.error_code)
        text = f"uldaq: {getattr(exc, 'error_message', '') or exc} (error {code})"
        if code == int(ul.ULError.OVERRUN):
            return DaqOverrun(text)
        if any(code == int(getattr(ul.ULError, n)) for n in DISCONNECTED_ERRORS
               if hasattr(ul.ULError, n)):
            return DaqDisconnected(text)
        return DeviceError(text)

    # -- life cycle ----------------------------------------------------------------------

    def open(self) -> DeviceInfo:
        """Find the device in the inventory, connect, get its analog-input subsystem."""
        ul = self._ul()
        self.close()
        found = self._call(ul.get_daq_device_inventory, ul.InterfaceType.USB)
        chosen = [d for d in found if not self.device
                  or self.device in (d.product_name, d.unique_id)]
        if not chosen:
            have = ", ".join(f"{d.product_name} ({d.unique_id})" for d in found) or "none"
            raise DaqDisconnected(f"uldaq: no device {self.device or ''!r} found; have: {have}")
        desc = chosen[0]
        self._dev = ul.DaqDevice(desc)
        self._call(self._dev.connect)
        self._ai = self._dev.get_ai_device()
        if self._ai is None:
            raise DeviceError(f"uldaq: {desc.product_name} has no analog input")
        n_ch = self._call(self._ai.get_info().get_num_chans)
        return DeviceInfo(self.name, desc.product_name, desc.unique_id, "", int(n_ch))

    def start(self, scan: ScanConfig) -> ScanStart:
        """Load the channels (a queue when they are not one contiguous range) and start a
        continuous scan into the ring; returns the rate ``a_in_scan`` reports."""
        ul = self._ul()
        ai = self._ai
        if ai is None:
            raise DaqDisconnected("uldaq: not open")
        chans = [c.channel for c in scan.channels]
        n = len(chans)
        first = scan.channels[0]
        contiguous = chans == list(range(chans[0], chans[0] + n)) and all(
            c.mode == first.mode and c.range == first.range for c in scan.channels)
        if not contiguous:
            queue = []
            for c in scan.channels:
                el = ul.AiQueueElement()
                el.channel = c.channel
                el.input_mode = getattr(ul.AiInputMode, MODE_NAMES[c.mode])
                el.range = getattr(ul.Range, RANGE_NAMES[c.range])
                queue.append(el)
            self._call(ai.a_in_load_queue, queue)
        per_block = scan.scans_per_block()
        self._ring_scans = max(int(scan.rate_hz * self.buffer_s), 10 * per_block)
        self._buf = ul.create_float_buffer(n, self._ring_scans)
        rate = self._call(ai.a_in_scan, chans[0], chans[0] + n - 1,
                          getattr(ul.AiInputMode, MODE_NAMES[first.mode]),
                          getattr(ul.Range, RANGE_NAMES[first.range]), self._ring_scans,
                          float(scan.rate_hz), ul.ScanOption.CONTINUOUS,
                          ul.AInScanFlag.DEFAULT, self._buf)
        self._ring = np.ctypeslib.as_array(self._buf).reshape(self._ring_scans, n)
        self._taken = 0
        self._per_block = scan.scans_per_block(rate)
        self._run += 1
        return ScanStart(float(rate), scan.rate_hz, self._run, self._per_block)

    def read(self, timeout_s: float) -> list[Block]:
        """The whole blocks written since the last read (waits up to ``timeout_s``)."""
        ul = self._ul()
        if self._ai is None or self._ring is None:
            raise DaqDisconnected("uldaq: not scanning")
        deadline = time.monotonic() + timeout_s
        while True:
            status, xfer = self._call(self._ai.get_scan_status)
            available = int(xfer.current_scan_count) - self._taken
            if available > self._ring_scans:
                self._ring = None
                raise DaqOverrun(f"uldaq: host ring overrun ({available} scans waiting, ring "
                                 f"holds {self._ring_scans})")
            if available >= self._per_block:
                break
            if status != ul.ScanStatus.RUNNING:
                self._ring = None
                raise DaqOverrun("uldaq: the scan stopped by itself")
            left = deadline - time.monotonic()
            if left <= 0:
                return []
            self._sleep(min(self.poll_s, left))
        n = (available // self._per_block) * self._per_block
        idx = np.arange(self._taken, self._taken + n) % self._ring_scans
        volts = self._ring[idx].astype(np.float64)
        first = self._taken
        self._taken += n
        return [Block(first + i, volts[i:i + self._per_block], None, self._run)
                for i in range(0, n, self._per_block)]

    def stop(self) -> None:
        """``scan_stop``."""
        if self._ai is not None:
            self._call(self._ai.scan_stop)
        self._ring = None

    def status(self) -> ScanStatus:
        """From ``get_scan_status``."""
        ul = self._ul()
        if self._ai is None:
            return ScanStatus(connected=False, running=False)
        try:
            status, xfer = self._call(self._ai.get_scan_status)
        except DaqOverrun:
            return ScanStatus(True, False, True, 0, self._taken)
        count = int(xfer.current_scan_count)
        return ScanStatus(True, status == ul.ScanStatus.RUNNING, False, count - self._taken,
                          count)

    def close(self) -> None:
        """Disconnect and release the device."""
        dev, self._dev, self._ai, self._ring = self._dev, None, None, None
        if dev is None:
            return
        ul = self._ul()
        for fn in (dev.disconnect, dev.release):
            try:
                fn()
            except ul.ULException as exc:
                log.debug("uldaq: %s on close: %s", fn.__name__, exc)
