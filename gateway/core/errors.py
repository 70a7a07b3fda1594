"""The one small exception family; messages name the file, key, line or byte offset."""

from __future__ import annotations


class SungateError(Exception):
    """Base of every error sungate raises on purpose."""


class ConfigError(SungateError):
    """A configuration file or value is wrong; the message names the file and the key."""


class DecodeError(SungateError):
    """Bytes could not be decoded; the message names the offset or line."""


class ProtocolError(SungateError):
    """A peer broke a wire protocol."""


class DeviceError(SungateError):
    """A device could not be opened, configured or read."""


class LogError(SungateError):
    """A log file is unreadable beyond repair or a log path is wrong."""


class ServiceUnavailable(SungateError):
    """A server the command needs (a fleet's PostgreSQL or NATS) did not answer."""
