"""Exception hierarchy shared by every service of the swarm stack.

Every error raised on purpose by project code derives from :class:`SwarmError`, so a
service shell can catch one type at its top level and exit with a clear message.
"""

from __future__ import annotations


class SwarmError(Exception):
    """Root of all project exceptions."""


class ProtocolError(SwarmError):
    """A wire message, key expression or id violates the protocol contract.

    Raised by :mod:`protocol.codec` for anything received that must be dropped (bad
    msgpack, unsupported schema version, wrong field types or shapes, spoofed sender) and
    by :mod:`protocol.keys` for malformed ids or keys.
    """


class ConfigError(SwarmError):
    """A configuration value is invalid, or a session cannot be opened with it."""
