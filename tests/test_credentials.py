"""The project's credentials (lidar_ips.credentials): keys, tokens, tickets."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.credentials import (
    AuthError,
    Role,
    bearer,
    check_ticket,
    digest,
    issue_ticket,
    matches,
    new_api_key,
    new_node_token,
    parse_secret,
)

SECRET = b"0123456789abcdef0123456789abcdef"


def test_a_new_key_parses_to_its_id_and_matches_only_its_digest() -> None:
    key = new_api_key()
    assert parse_secret(key.secret, "key") == key.key_id
    assert matches(key.secret, key.digest)
    other = new_api_key()
    assert other.secret != key.secret and not matches(other.secret, key.digest)
    assert key.secret not in key.digest and len(key.digest) == 64


def test_a_node_token_is_not_an_api_key() -> None:
    tok = new_node_token()
    assert parse_secret(tok.secret, "node") == tok.key_id
    with pytest.raises(AuthError, match="malformed API key"):
        parse_secret(tok.secret, "key")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=120))
def test_any_text_is_an_id_or_an_auth_error_that_never_echoes_it(text: str) -> None:
    try:
        key_id = parse_secret(text, "key")
    except AuthError as exc:
        assert str(exc) == "malformed API key"  # the same words whatever was sent
    else:
        assert text.startswith(f"lips_key_{key_id}_")


def test_bearer_header() -> None:
    assert bearer("Bearer abc") == "abc"
    assert bearer("bearer  abc ") == "abc"
    for bad in (None, "", "Basic abc", "Bearer", "Bearer   "):
        with pytest.raises(AuthError):
            bearer(bad)


def test_a_ticket_round_trips_and_expires() -> None:
    t = issue_ticket(SECRET, "AbCdEfGh", Role.operator, now_s=1000.0, ttl_s=60)
    got = check_ticket(SECRET, t, now_s=1059.0)
    assert (got.key_id, got.role, got.expires_s) == ("AbCdEfGh", Role.operator, 1060)
    with pytest.raises(AuthError, match="expired"):
        check_ticket(SECRET, t, now_s=1061.0)
    with pytest.raises(AuthError, match="invalid"):
        check_ticket(b"another secret of enough length", t, now_s=1000.0)


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=0), st.characters(codec="ascii"))
def test_any_change_to_a_ticket_is_refused(pos: int, ch: str) -> None:
    t = issue_ticket(SECRET, "AbCdEfGh", Role.viewer, now_s=0.0)
    i = pos % len(t)
    forged = t[:i] + ch + t[i + 1 :]
    if forged == t:
        return
    with pytest.raises(AuthError):
        check_ticket(SECRET, forged, now_s=0.0)


def test_a_viewer_ticket_cannot_be_raised_to_admin() -> None:
    t = issue_ticket(SECRET, "AbCdEfGh", Role.viewer, now_s=0.0)
    with pytest.raises(AuthError, match="invalid"):
        check_ticket(SECRET, t.replace(".viewer.", ".admin."), now_s=0.0)


def test_roles_are_ordered_and_parsed() -> None:
    assert Role.admin > Role.operator > Role.viewer
    assert Role.parse("operator") is Role.operator
    with pytest.raises(AuthError, match="unknown role"):
        Role.parse("root")


def test_the_digest_is_sha256_hex() -> None:
    assert digest("x") == "2d711642b726b04401627ca9fbac32f5c8530fb1903cc4db02258717921a4881"
