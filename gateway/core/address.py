"""``HOST:PORT`` as the command line and the car file write it (IPv6 hosts in brackets)."""

from __future__ import annotations


def parse_host_port(text: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT``; ValueError naming the text when it is not one."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)
