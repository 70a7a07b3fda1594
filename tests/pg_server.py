"""A PostgreSQL server of the test run's own: Debian's binaries, a temp data directory,
a free loopback port, stopped at the end. Skips (saying why) where there is none."""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

SUPERUSER = "sungate"


def _bindir() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgServer:
    """A server of the test run's own in a temp directory: :meth:`stop` and :meth:`start`
    it again (same port, same data) to test what clients do meanwhile; :meth:`close` ends
    it and removes its files. Not ``durable``: no fsync (tests); durable: the defaults."""

    def __init__(self, *, durable: bool = False) -> None:
        bindir = _bindir()
        if bindir is None:
            pytest.skip("no PostgreSQL server binaries (initdb): make test installs Debian's "
                        "postgresql where it may (root and apt); elsewhere apt-get install "
                        "postgresql")
        self.bindir = bindir
        self._tmp = tempfile.TemporaryDirectory(prefix="sungate-pg-")
        tmp = Path(self._tmp.name)
        self.data, sock = tmp / "data", tmp / "sock"
        self.log = tmp / "log"
        sock.mkdir()
        self._prefix: list[str] = []
        if os.geteuid() == 0:  # initdb refuses to run as root: the package's postgres user does
            shutil.chown(tmp, "postgres")
            shutil.chown(sock, "postgres")
            self._prefix = ["runuser", "-u", "postgres", "--"]
        try:
            subprocess.run([*self._prefix, str(bindir / "initdb"), "-D", str(self.data), "-A",
                            "trust", "-U", SUPERUSER, "--no-sync", "-E", "UTF8"], check=True,
                           capture_output=True, timeout=120)
            self.port = _free_port()
            self._opts = f"-p {self.port} -k {sock} -c listen_addresses=127.0.0.1"
            if not durable:
                self._opts += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
            self.start()
        except BaseException:
            self._tmp.cleanup()
            raise
        self.url = f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/postgres"

    def _pg_ctl(self, *args: str, check: bool = True) -> None:
        subprocess.run([*self._prefix, str(self.bindir / "pg_ctl"), "-D", str(self.data),
                        *args], check=check, capture_output=True, timeout=90)

    def start(self) -> None:
        """Start the server (waits until it accepts connections)."""
        self._pg_ctl("-o", self._opts, "-w", "-t", "60", "-l", str(self.log), "start")

    def stop(self, mode: str = "fast") -> None:
        """Stop the server: ``fast`` ends every session (a restart, a failover)."""
        self._pg_ctl("-m", mode, "-w", "stop")

    def postmaster_pid(self) -> int:
        """The server's main process (SIGSTOP it: a server that accepts and never answers)."""
        return int((self.data / "postmaster.pid").read_text().split()[0])

    def close(self) -> None:
        """Stop the server for good and remove its files."""
        self._pg_ctl("-m", "immediate", "stop", check=False)
        self._tmp.cleanup()


@contextlib.contextmanager
def pg_server() -> Iterator[PgServer]:
    """A fresh server of its own (see :class:`PgServer`), closed at the end."""
    server = PgServer()
    try:
        yield server
    finally:
        server.close()


@contextlib.contextmanager
def postgres() -> Iterator[str]:
    """The URL of a fresh server (superuser ``sungate``, trust on loopback)."""
    with pg_server() as server:
        yield server.url


_SHARED: pytest.StashKey[PgServer] = pytest.StashKey()


def shared_postgres(request: pytest.FixtureRequest) -> str:
    """The URL of one server for the whole test session (started by the first test that
    asks, stopped when the session ends), whichever module asks."""
    pytest.importorskip("psycopg", reason="psycopg is not installed (a runtime dependency)")
    config = request.config
    server = config.stash.get(_SHARED, None)
    if server is None:
        server = config.stash[_SHARED] = PgServer()
        config.add_cleanup(server.close)
    return server.url


def new_database(url: str, name: str) -> str:
    """A fresh database on the server; its URL."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as db:
        db.execute(f'DROP DATABASE IF EXISTS "{name}"')
        db.execute(f'CREATE DATABASE "{name}"')
    return url.rsplit("/", 1)[0] + "/" + name
