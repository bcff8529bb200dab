"""Credentials: API keys, node tokens and WebSocket tickets (pure; no I/O, no framework).

**API keys and node tokens** are 32 random bytes, shown once at creation as
``lips_<kind>_<id>_<secret>`` (URL-safe base64). Only the id and a SHA-256 of the whole
string are stored. A fast hash is right here, unlike for passwords: the secret has 256 bits
of entropy, so nothing is gained by making each guess slower, and every request checks one.
The id makes the lookup an index hit, and the comparison of hashes is constant-time
(``hmac.compare_digest``) so response times say nothing about how much of a guess matched.

**Roles** are ordered: ``viewer`` reads; ``operator`` also calibrates and edits sites;
``admin`` also manages keys and nodes. ``role >= needed`` is the check.

**Tickets** let a browser's WebSocket authenticate, since a browser cannot set headers on
one: ``POST /api/v1/ws/tickets`` with a key returns a short-lived ticket that the page passes
as ``?ticket=``. A ticket is ``<key id>.<role>.<expiry unix s>.<nonce>.<HMAC-SHA256>`` signed
with the deployment's secret (a setting, so several gateway processes accept each other's
tickets); it is useless after ``ttl`` seconds and names its key, so a revoked key's tickets
fail their lookup.
"""

from __future__ import annotations

import base64
import enum
import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from lidar_ips.errors import LidarIpsError

#: tickets live this long by default (s): long enough to open a socket, short enough to leak
TICKET_TTL_S = 60
_TOKEN = re.compile(r"^lips_(key|node)_([A-Za-z0-9]{8})_([A-Za-z0-9_-]{43})$")


class AuthError(LidarIpsError):
    """Missing, malformed, unknown, expired or insufficient credentials (HTTP 401/403)."""


class Role(enum.IntEnum):
    """What a key may do; a higher role includes the lower ones."""

    viewer = 1
    operator = 2
    admin = 3

    @classmethod
    def parse(cls, name: str) -> Role:
        try:
            return cls[name]
        except KeyError:
            choices = ", ".join(r.name for r in cls)
            raise AuthError(f"unknown role {name!r} (expected one of {choices})") from None


@dataclass(frozen=True)
class NewSecret:
    """A freshly made key or token: ``secret`` is shown once; store ``key_id`` and ``digest``."""

    key_id: str
    secret: str
    digest: str


def _new(kind: str) -> NewSecret:
    alphabet = "ABCDEFGHJKLMNPQRSTUVWXYZabcdefghijkmnopqrstuvwxyz23456789"
    key_id = "".join(secrets.choice(alphabet) for _ in range(8))
    body = base64.urlsafe_b64encode(secrets.token_bytes(32)).decode().rstrip("=")
    secret = f"lips_{kind}_{key_id}_{body}"
    return NewSecret(key_id=key_id, secret=secret, digest=digest(secret))


def new_api_key() -> NewSecret:
    """A new API key (its role is stored beside its digest)."""
    return _new("key")


def new_node_token() -> NewSecret:
    """A new node token (the node sends it as ``Authorization: Bearer`` on its stream)."""
    return _new("node")


def digest(secret: str) -> str:
    """SHA-256 hex of a key or token: what the database keeps."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def parse_secret(secret: str, kind: str) -> str:
    """The id of a well-formed key (``kind`` "key") or token ("node"); AuthError otherwise.

    The error never repeats the secret (it would end up in logs)."""
    m = _TOKEN.match(secret)
    if m is None or m.group(1) != kind:
        what = "API key" if kind == "key" else "node token"
        raise AuthError(f"malformed {what}")
    return m.group(2)


def matches(secret: str, stored_digest: str) -> bool:
    """Whether ``secret`` is the one whose digest was stored; constant-time."""
    return hmac.compare_digest(digest(secret), stored_digest)


def bearer(header: str | None) -> str:
    """The credential of an ``Authorization: Bearer <x>`` header; AuthError when absent."""
    if not header:
        raise AuthError("missing Authorization header (expected 'Bearer <key>')")
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise AuthError("Authorization header must be 'Bearer <key>'")
    return value.strip()


# ---------------------------------------------------------------------- tickets


@dataclass(frozen=True)
class Ticket:
    key_id: str
    role: Role
    expires_s: int


def _sign(signing_secret: bytes, payload: str) -> str:
    mac = hmac.new(signing_secret, payload.encode("ascii"), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac).decode().rstrip("=")


def issue_ticket(
    signing_secret: bytes, key_id: str, role: Role, now_s: float, ttl_s: int = TICKET_TTL_S
) -> str:
    """A ticket for the WebSocket of the key ``key_id`` with ``role``, valid ``ttl_s``."""
    if len(signing_secret) < 16:
        raise AuthError("the ticket signing secret must be at least 16 bytes")
    payload = f"{key_id}.{role.name}.{int(now_s) + ttl_s}.{secrets.token_hex(8)}"
    return f"{payload}.{_sign(signing_secret, payload)}"


def check_ticket(signing_secret: bytes, ticket: str, now_s: float) -> Ticket:
    """The key and role a ticket was issued for; AuthError if forged, malformed or expired.

    The caller still looks the key up, so a ticket of a revoked key is refused too."""
    parts = ticket.split(".")
    if len(parts) != 5:
        raise AuthError("malformed ticket")
    key_id, role_name, expires, _nonce, mac = parts
    payload = ".".join(parts[:4])
    if not hmac.compare_digest(_sign(signing_secret, payload), mac):
        raise AuthError("invalid ticket")
    try:
        expires_s = int(expires)
    except ValueError:
        raise AuthError("malformed ticket") from None
    if now_s > expires_s:
        raise AuthError("expired ticket (get a new one from POST /api/v1/ws/tickets)")
    return Ticket(key_id=key_id, role=Role.parse(role_name), expires_s=expires_s)
