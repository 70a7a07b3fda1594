"""Run real sungate processes; every process started here is stopped at the end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

SUNGATE = [sys.executable, "-m", "gateway.cli"]


class Procs:
    """Started processes, killed at teardown if still running."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, *args: str, **kw) -> subprocess.Popen[str]:
        kw.setdefault("stderr", subprocess.PIPE)
        p = subprocess.Popen([*SUNGATE, *args], stdout=subprocess.PIPE, text=True, **kw)
        self.procs.append(p)
        return p

    def run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*SUNGATE, *args], capture_output=True, text=True,
                              timeout=timeout, check=False)

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for stream in (p.stdout, p.stderr):
                if stream:
                    stream.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    try:
        yield ps
    finally:
        ps.stop_all()


def wait_for_ports(path: Path, proc: subprocess.Popen[str], timeout_s: float = 15) -> dict:
    """The emulator's {device: path} once it has written them."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists():
            return json.loads(path.read_text())
        if proc.poll() is not None:
            raise AssertionError(f"emulator exited {proc.returncode}: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError("emulator wrote no ports file")


def cat(procs: Procs, *args: str) -> list[dict]:
    """`sungate log cat` output as records."""
    res = procs.run("log", "cat", *args)
    assert res.returncode == 0, res.stderr
    return [json.loads(line) for line in res.stdout.splitlines() if line.strip()]


@pytest.fixture(autouse=True)
def _env(monkeypatch) -> None:
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    os.environ.setdefault("PYTHONDONTWRITEBYTECODE", "1")
