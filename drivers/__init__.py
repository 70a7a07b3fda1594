"""Device drivers: a sans-IO codec and a thin transport per device.

``DRIVERS`` maps a device's name in the car file (``[devices.NAME]``) to its driver class
(module, class), as ``drivers.daq.BACKENDS`` does for DAQ backends; a driver's module is
imported only when a car uses it. Every driver class has
``from_config(settings, publish, clock, *, source)`` taking its own settings table.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from gateway.core.errors import ConfigError

DRIVERS: Mapping[str, tuple[str, str]] = MappingProxyType({
    "wtgahrs1": ("drivers.wtgahrs1", "Wtgahrs1Driver"),
    "nmea": ("drivers.nmea", "NmeaDriver"),
    "can": ("drivers.motor_can", "MotorCanDriver"),
    "daq": ("drivers.daq.driver", "DaqDriver"),
})


def driver_class(name: str) -> Any:
    """The driver class registered as ``name`` (its module imported now)."""
    try:
        module_name, class_name = DRIVERS[name]
    except KeyError:
        raise ConfigError(f"unknown device {name!r}; known: {', '.join(DRIVERS)}") from None
    return getattr(importlib.import_module(module_name), class_name)
