"""The setter of a frozen slots dataclass's field, for the hot paths that build many.

A frozen dataclass's ``__init__`` goes through ``object.__setattr__`` per field; calling
the slot's own descriptor is several times cheaper. Used where one value object is made
per received frame or logged message (Record, CanFrame, FrameEvent, LogMessage).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def slot_setter(cls: type, name: str) -> Callable[[Any, Any], None]:
    """``cls.<name>.__set__``: sets the slot ``name`` on an instance of ``cls``."""
    setter: Callable[[Any, Any], None] = vars(cls)[name].__set__
    return setter
