"""The keys of the plan datagram path (:mod:`protocol.datagram`): one per member, derived
from the relay's.

The swarm's credentials (:func:`protocol.auth.write_bundle`) hold one random *relay key*
(``plan.key``), which only the plan relay has. Every member of the swarm (each
``agent-<id>``, the coordinator, the other users of :mod:`protocol.auth`) gets its own
*member key* (``plan-<user>.key``), derived from the relay key and the member's user name
(:func:`member_key`). The relay derives any member's key when it needs it; a member knows
only its own. So a member can tag datagrams in its own name only, and only the relay can
tag a datagram for a given receiver: a member holding its key cannot speak for another.

Files (0600, hex): the relay key file holds the key alone; a member key file holds
``<user> <key>``, so that a process given the wrong file is told so instead of sending
datagrams nobody accepts. A process finds its file through :data:`PLAN_KEY_ENV`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from pathlib import Path

from protocol import keys
from protocol.errors import ConfigError

__all__ = [
    "PLAN_KEY_BYTES",
    "PLAN_KEY_ENV",
    "load_member_key",
    "load_relay_key",
    "member_key",
    "member_key_text",
]

PLAN_KEY_ENV = "SWARM_PLAN_KEY_FILE"  # the plan key file of this process (hex)
PLAN_KEY_BYTES = 32
_MIN_KEY_BYTES = 16
_DERIVE = b"swarm plan datagram member key\x00"


def member_key(relay_key: bytes, member: str) -> bytes:
    """The key of ``member`` (a user name): HMAC-SHA256 of its name under the relay key."""
    return hmac.digest(relay_key, _DERIVE + member.encode(), hashlib.sha256)


def member_key_text(member: str, relay_key: bytes) -> str:
    """The contents of ``member``'s key file: ``<member> <hex key>``."""
    return f"{member} {member_key(relay_key, member).hex()}\n"


def _read(path: str | None, what: str) -> tuple[str, list[str]]:
    path = path or os.environ.get(PLAN_KEY_ENV) or None
    if path is None:
        raise ConfigError(f"the plan datagram path needs {what}: set {PLAN_KEY_ENV} to its "
                          "file (swarm credentials writes plan.key for the relay and "
                          "plan-<user>.key for each member)")
    try:
        return path, Path(path).read_text().split()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"plan key file {path}: {exc}") from None


def _key(path: str, text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError as exc:
        raise ConfigError(f"plan key file {path}: {exc}") from None
    if len(key) < _MIN_KEY_BYTES:
        raise ConfigError(f"plan key file {path}: {len(key)} bytes, expected at least "
                          f"{_MIN_KEY_BYTES}")
    return key


def load_relay_key(path: str | None = None) -> bytes:
    """The relay key from ``path``, else from the file ``$SWARM_PLAN_KEY_FILE`` names.

    :raises ConfigError: no file, unreadable, a member's key file, or not a key of at least
        16 bytes.
    """
    path, words = _read(path, "the swarm's relay key")
    if len(words) == 2:
        raise ConfigError(f"plan key file {path} is the member key of {words[0]!r}; the "
                          "relay needs the swarm's plan.key")
    if len(words) != 1:
        raise ConfigError(f"plan key file {path}: expected one hex key")
    return _key(path, words[0])


def load_member_key(path: str | None = None, expect: str | None = None
                    ) -> tuple[str, bytes]:
    """``(member, key)`` from ``path``, else from the file ``$SWARM_PLAN_KEY_FILE`` names;
    ``expect``: the member it must be (the user this process logs in as).

    :raises ConfigError: no file, unreadable, the relay's key file, not ``<user> <key>``, or
        another member's.
    """
    path, words = _read(path, "this process's own plan key")
    if len(words) == 1:
        raise ConfigError(f"plan key file {path} is the swarm's relay key (plan.key), which "
                          "only the plan relay holds; give this process its own "
                          "plan-<user>.key")
    if len(words) != 2 or not keys.is_valid_id(words[0]):
        raise ConfigError(f"plan key file {path}: expected '<user> <hex key>'")
    if expect is not None and words[0] != expect:
        raise ConfigError(f"plan key file {path} is the key of {words[0]!r}, not of "
                          f"{expect!r}: give each process its own plan-<user>.key")
    return words[0], _key(path, words[1])
