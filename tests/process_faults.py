"""``sungate`` in a child process with disk and clock faults that a test drives by files.

``python -m tests.process_faults ARGS...`` runs ``sungate ARGS...`` after installing, for
each environment variable that is set:

- ``SUNGATE_FSYNC_JOURNAL=FILE``: every ``os.fsync`` under ``SUNGATE_FAULT_ROOT`` is
  appended to FILE once it returned (``F<TAB>path<TAB>size`` for a file,
  ``D<TAB>path<TAB>names`` for a directory): what a power cut would keep
  (:func:`power_cut` applies it after a SIGKILL).
- ``SUNGATE_FREE_BYTES=FILE``: while FILE exists, ``os.statvfs`` under the root reports
  the number of bytes FILE holds as free (a disk that fills up, then empties).
- ``SUNGATE_ENOSPC=FILE``: while FILE exists, ``os.pwrite``/``os.write`` to ``.mcap``
  files under the root fail with ENOSPC, a part of the data written first (a full disk).
- ``SUNGATE_CLOCK_STEP=FILE``: ``time.time``/``time.time_ns`` return host UTC plus the
  nanoseconds FILE holds (an NTP step of the wall clock, monotonic time untouched).

Installed before the project is imported, so defaults bound at import see the patches.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

ENV_ROOT = "SUNGATE_FAULT_ROOT"
ENV_FSYNC_JOURNAL = "SUNGATE_FSYNC_JOURNAL"
ENV_FREE_BYTES = "SUNGATE_FREE_BYTES"
ENV_ENOSPC = "SUNGATE_ENOSPC"
ENV_CLOCK_STEP = "SUNGATE_CLOCK_STEP"


def start(procs: Any, env: Mapping[str, str], *args: str,
          stderr: Any = subprocess.PIPE) -> subprocess.Popen[str]:
    """Start ``sungate ARGS`` under these faults; ``procs`` (the fixture) stops it."""
    p = subprocess.Popen([sys.executable, "-m", "tests.process_faults", *args],
                         stdout=subprocess.PIPE, stderr=stderr, text=True,
                         env={**os.environ, **env})
    procs.procs.append(p)
    return p


def run(env: Mapping[str, str], *args: str, timeout: float = 60
        ) -> subprocess.CompletedProcess[str]:
    """Run ``sungate ARGS`` under these faults to its end."""
    return subprocess.run([sys.executable, "-m", "tests.process_faults", *args],
                          capture_output=True, text=True, timeout=timeout, check=False,
                          env={**os.environ, **env})


def _fd_path(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return ""


def _under(root: str, path: str) -> bool:
    return path == root or path.startswith(root + os.sep)


def _install_fsync_journal(root: str, journal: str) -> None:
    real_fsync = os.fsync
    out = os.open(journal, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    lock = threading.Lock()

    def fsync(fd: int) -> None:
        real_fsync(fd)  # a failed fsync makes nothing durable: it raises before the note
        path = _fd_path(fd)
        if not _under(root, path):
            return
        st = os.fstat(fd)
        if os.path.isdir(path):
            line = f"D\t{path}\t{json.dumps(sorted(os.listdir(path)))}\n"
        else:
            line = f"F\t{path}\t{st.st_size}\n"
        with lock:
            os.write(out, line.encode())  # one O_APPEND write: a kill never tears it

    os.fsync = fsync


def _install_free_bytes(root: str, control: Path) -> None:
    real_statvfs = os.statvfs

    def statvfs(path: Any) -> os.statvfs_result:
        st = real_statvfs(path)
        if not _under(root, os.path.abspath(os.fspath(path))):
            return st
        try:
            free = int(control.read_text())
        except (OSError, ValueError):
            return st
        blocks = free // st.f_frsize
        return os.statvfs_result((st.f_bsize, st.f_frsize, st.f_blocks, blocks, blocks,
                                  st.f_files, st.f_ffree, st.f_favail, st.f_flag,
                                  st.f_namemax))

    os.statvfs = statvfs


def _install_enospc(root: str, control: Path) -> None:
    real_pwrite, real_write = os.pwrite, os.write
    torn: set[int] = set()  # fds whose last write was cut short by the full disk

    def full(fd: int) -> bool:
        path = _fd_path(fd)
        return path.endswith(".mcap") and _under(root, path) and control.exists()

    def pwrite(fd: int, data: Any, offset: int) -> int:
        if full(fd):
            if fd in torn or len(data) < 2:
                torn.discard(fd)
                raise OSError(errno.ENOSPC, "No space left on device (injected)")
            torn.add(fd)  # the last free blocks take a part of it
            return real_pwrite(fd, bytes(data[: len(data) // 2]), offset)
        return real_pwrite(fd, data, offset)

    def write(fd: int, data: Any) -> int:
        if full(fd):
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
        return real_write(fd, data)

    os.pwrite, os.write = pwrite, write


def _install_clock_step(control: Path) -> None:
    real_ns = time.time_ns
    cache = {"offset_ns": 0, "next_read": 0.0}

    def offset_ns() -> int:
        now = time.monotonic()
        if now >= cache["next_read"]:
            cache["next_read"] = now + 0.02
            try:
                cache["offset_ns"] = int(control.read_text())
            except (OSError, ValueError):
                cache["offset_ns"] = 0
        return cache["offset_ns"]

    time.time_ns = lambda: real_ns() + offset_ns()
    time.time = lambda: (real_ns() + offset_ns()) / 1e9


def install(env: Mapping[str, str]) -> None:
    """Install the faults the environment asks for."""
    root = os.path.abspath(env.get(ENV_ROOT, "/nonexistent"))
    if env.get(ENV_FSYNC_JOURNAL):
        _install_fsync_journal(root, env[ENV_FSYNC_JOURNAL])
    if env.get(ENV_FREE_BYTES):
        _install_free_bytes(root, Path(env[ENV_FREE_BYTES]))
    if env.get(ENV_ENOSPC):
        _install_enospc(root, Path(env[ENV_ENOSPC]))
    if env.get(ENV_CLOCK_STEP):
        _install_clock_step(Path(env[ENV_CLOCK_STEP]))


def read_journal(journal: Path) -> tuple[dict[str, int], dict[str, set[str]]]:
    """From an fsync journal: per file the length its last fsync covered, per directory
    the names its last fsync covered."""
    files: dict[str, int] = {}
    entries: dict[str, set[str]] = {}
    if not journal.exists():
        return files, entries
    for line in journal.read_text().splitlines():
        kind, path, value = line.split("\t", 2)
        if kind == "F":
            files[path] = int(value)
        else:
            entries[path] = set(json.loads(value))
    return files, entries


def power_cut(root: Path, journal: Path, rng: random.Random,
              keep: Callable[[Path], bool] = lambda _p: False) -> dict[Path, int]:
    """Make ``root`` what a power cut leaves after the process writing it was killed:
    files cut to their last fsync, plus up to 600 B of junk where unsynced bytes were
    (a page half written), files
    and directories whose entry was never synced removed. ``keep(path)`` spares files
    that are not the writer's (its own journal). Returns the surviving files' lengths."""
    files, entries = read_journal(journal)
    root = root.resolve()

    def survives(path: Path) -> bool:
        while path != root:
            if path.name not in entries.get(str(path.parent), set()):
                return False
            path = path.parent
        return True

    lengths: dict[Path, int] = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        if keep(path):
            continue
        if not survives(path):
            path.unlink()
            continue
        n = files.get(str(path), 0)
        unsynced = path.stat().st_size > n  # a write was in flight: a page half written
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 600)))
        with open(path, "r+b") as f:
            f.truncate(n)
            if unsynced and path.suffix == ".mcap" and n > 0:
                f.seek(n)
                f.write(junk)
        lengths[path] = n
    for d in sorted((p for p in root.rglob("*") if p.is_dir()), reverse=True):
        if d.exists() and not survives(d):
            shutil.rmtree(d)
    return lengths


def main(argv: list[str]) -> int:
    install(os.environ)
    from gateway.cli.app import main as sungate_main

    return sungate_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
