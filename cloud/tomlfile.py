"""Reading the cloud's small TOML files (tokens, API tokens): one place for the errors."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from gateway.core.errors import ConfigError


def read_toml(path: Path) -> dict[str, Any]:
    """The file's tables; ConfigError names the file for a missing, unreadable, non-UTF-8
    or malformed one."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
