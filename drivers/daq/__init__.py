"""The DAQ acquisition path: one API, backends chosen by name, a driver that makes records.

``BACKENDS`` maps a config name to (module, class), like python-can's interface table;
a backend's module is imported only when that backend is asked for, so the optional
``uldaq`` library is needed only by cars that configure it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType

from drivers.daq.api import (
    MODES,
    RANGES,
    BackendOptions,
    Block,
    DaqBackend,
    DaqDisconnected,
    DaqOverrun,
    DeviceInfo,
    ScanChannel,
    ScanConfig,
    ScanStart,
    ScanStatus,
)
from gateway.core.errors import ConfigError

BACKENDS: Mapping[str, tuple[str, str]] = MappingProxyType({
    "stream": ("drivers.daq.stream", "StreamBackend"),
    "uldaq": ("drivers.daq.uldaq_backend", "UldaqBackend"),
    "emulated": ("drivers.daq.emulated", "EmulatedBackend"),
})


def backend_class(name: str) -> type[DaqBackend]:
    """The backend class registered as ``name`` (its module imported now)."""
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown DAQ backend {name!r}; allowed: "
                          f"{', '.join(BACKENDS)}") from None
    cls: type[DaqBackend] = getattr(importlib.import_module(module_name), class_name)
    return cls


def create_backend(name: str, options: BackendOptions) -> DaqBackend:
    """A new, unopened backend ``name`` built from ``options``."""
    return backend_class(name).from_options(options)


__all__ = [
    "BACKENDS", "MODES", "RANGES", "BackendOptions", "Block", "DaqBackend", "DaqDisconnected",
    "DaqOverrun", "DeviceInfo", "ScanChannel", "ScanConfig", "ScanStart", "ScanStatus",
    "backend_class", "create_backend",
]
