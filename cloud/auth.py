"""Who may use the cloud's HTTP API: viewer and operator tokens, and a rate limit per caller.

``--api-tokens F`` is TOML with ``[viewers] name = "token"`` and ``[operators] name =
"token"``: viewers read, operators also queue commands. A token is compared with every
known one in constant time (no early exit on the first match either), so the time an
answer takes says nothing about how much of a guess was right.
"""

from __future__ import annotations

import hmac
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from cloud.tomlfile import read_toml
from gateway.core.errors import ConfigError

Role = Literal["viewer", "operator"]
MIN_TOKEN_CHARS = 8
_SECTIONS: dict[str, Role] = {"viewers": "viewer", "operators": "operator"}


@dataclass(frozen=True, slots=True)
class Caller:
    """An authenticated caller: the token's name and role."""

    name: str
    role: Role

    @property
    def may_command(self) -> bool:
        """Operators may queue commands."""
        return self.role == "operator"


LOOPBACK_CALLER = Caller("loopback", "operator")  # no --api-tokens: loopback is trusted


@dataclass(frozen=True)
class ApiTokens:
    """The tokens of ``--api-tokens``: token bytes → caller."""

    entries: tuple[tuple[bytes, Caller], ...]

    def caller(self, token: str) -> Caller | None:
        """The caller holding ``token``, or None; constant time in the token's content."""
        given = token.encode("utf-8", "surrogateescape")
        found: Caller | None = None
        for secret, who in self.entries:
            if hmac.compare_digest(given, secret) and found is None:
                found = who
        return found


def load_api_tokens(path: Path) -> ApiTokens:
    """Read ``--api-tokens``; ConfigError names the file and the key that is wrong."""
    data = read_toml(path)
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown table {unknown[0]!r}; use [viewers] and "
                          "[operators]")
    entries: list[tuple[bytes, Caller]] = []
    seen: set[str] = set()
    for section, role in _SECTIONS.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: {section} must be a table of name = \"token\"")
        for name, token in table.items():
            where = f"{path}: {section}.{name}"
            if not isinstance(token, str) or len(token) < MIN_TOKEN_CHARS:
                raise ConfigError(f"{where}: the token must be a string of at least "
                                  f"{MIN_TOKEN_CHARS} characters")
            if token in seen:
                raise ConfigError(f"{where}: the same token is given twice")
            seen.add(token)
            entries.append((token.encode("utf-8"), Caller(name, role)))
    if not entries:
        raise ConfigError(f"{path}: no tokens; give [viewers] and/or [operators] entries")
    return ApiTokens(tuple(entries))


@dataclass
class RateLimit:
    """A token bucket per caller key: ``rate`` requests/s, bursts of ``burst``."""

    rate: float = 50.0
    burst: float = 200.0
    max_keys: int = 10_000
    _buckets: dict[str, tuple[float, float]] = field(default_factory=dict)  # key -> (level, t)

    def allow(self, key: str, now: float | None = None) -> float:
        """0 when the request may go; else the seconds until it could."""
        t = time.monotonic() if now is None else now
        level, last = self._buckets.get(key, (self.burst, t))
        level = min(self.burst, level + (t - last) * self.rate)
        if level < 1.0:
            self._buckets[key] = (level, t)
            return (1.0 - level) / self.rate
        if len(self._buckets) >= self.max_keys and key not in self._buckets:
            self._buckets.clear()  # a flood of callers: forget them all, not the memory
        self._buckets[key] = (level - 1.0, t)
        return 0.0
