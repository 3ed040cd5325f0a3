"""The API key of the live critic, sent as openpi's policy client sends one (standard library only).

A server started with a key (`vf serve --api-key KEY`, or $VF_API_KEY) refuses a websocket
whose opening request lacks the header `Authorization: Api-Key KEY` with HTTP 401; its health
check stays open. The client sends the header when given a key (or finds $VF_API_KEY).
"""

from __future__ import annotations

import hmac
import os

API_KEY_ENV = "VF_API_KEY"
HEADER = "Authorization"


def env_key() -> str | None:
    """The key in $VF_API_KEY, or None when it is unset or empty."""
    return os.environ.get(API_KEY_ENV) or None


def auth_headers(api_key: str | None) -> dict[str, str] | None:
    """The header a client sends for `api_key` (None: no header)."""
    return {HEADER: f"Api-Key {api_key}"} if api_key else None


def key_matches(sent: str | None, api_key: str) -> bool:
    """Whether a request's Authorization header carries `api_key` (compared in constant time)."""
    return hmac.compare_digest((sent or "").encode(), f"Api-Key {api_key}".encode())
