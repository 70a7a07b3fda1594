"""Injectable time sources for deterministic clocks in tests."""

from __future__ import annotations

from gateway.core.clock import NS_PER_S, Clock

UTC0 = 1_797_192_900 * NS_PER_S  # 2026-12-13T20:15:00Z


class FakeTime:
    """The test moves time; nothing else does."""

    def __init__(self, utc0_ns: int = UTC0, mono0_ns: int = 0) -> None:
        self.utc0_ns = utc0_ns
        self.mono_ns = mono0_ns
        self._mono0 = mono0_ns
        self.slept: list[float] = []

    def monotonic_ns(self) -> int:
        return self.mono_ns

    def time_ns(self) -> int:
        return self.utc0_ns + self.mono_ns - self._mono0

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)

    def advance(self, seconds: float) -> None:
        self.mono_ns += int(seconds * NS_PER_S)

    def clock(self, speedup: float = 1.0, **kwargs: object) -> Clock:
        """A Clock driven by this fake."""
        return Clock(speedup, monotonic_ns=self.monotonic_ns, time_ns=self.time_ns,
                     sleep=self.sleep, **kwargs)  # type: ignore[arg-type]
