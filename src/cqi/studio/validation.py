"""Checking what a request asks for: a capped JSON body that is one object with known fields of
the right types; every failure an :class:`ApiError` with a status and a message for the page."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

from starlette.requests import ClientDisconnect, Request

MAX_BODY_BYTES = 64 * 1024


class ApiError(Exception):
    """A request the studio refuses: ``status`` (4xx) and a message saying what to change."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows")


async def json_body(request: Request, allowed: Iterable[str], max_bytes: int = MAX_BODY_BYTES) -> dict[str, Any]:
    """The request's JSON object (an empty body is ``{}``), read up to ``max_bytes`` and no
    further; only the fields ``allowed``. The content type must be ``application/json``."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    declared = request.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > max_bytes):
        raise ApiError(413, f"the request body is larger than {max_bytes} bytes")
    data = bytearray()
    try:
        async for chunk in request.stream():
            data += chunk
            if len(data) > max_bytes:
                raise ApiError(413, f"the request body is larger than {max_bytes} bytes")
    except ClientDisconnect:
        raise ApiError(400, "the request ended before its body") from None
    # Only JSON, even for an empty body: a page of another site cannot send that without asking
    # first (a CORS preflight, which the studio never answers), so it cannot make edits.
    if kind != "application/json":
        raise ApiError(415, f"send the request as JSON (Content-Type: application/json), not {kind or 'no type'}")
    if not data.strip():
        body: Any = {}
    else:
        try:
            body = json.loads(bytes(data).decode("utf-8"), parse_constant=_no_constants)
        except UnicodeDecodeError:
            raise ApiError(400, "the request body is not UTF-8 text") from None
        except (ValueError, RecursionError) as e:
            raise ApiError(400, f"the request body is not valid JSON: {str(e)[:120]}") from None
    if not isinstance(body, dict):
        raise ApiError(400, f"the request body must be a JSON object, got {type(body).__name__}")
    unknown = sorted(set(body) - set(allowed))
    if unknown:
        known = ", ".join(allowed) or "none"
        raise ApiError(400, f"unknown field {shown(unknown[0])} (fields of this request: {known})")
    return body


def shown(value: Any, limit: int = 60) -> str:
    """A value as a message quotes it, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def integer(body: dict[str, Any], name: str, low: int, high: int, default: int | None = None) -> int:
    """Field ``name``: a whole number in ``[low, high]`` (``default`` when absent, if given)."""
    value = body.get(name, default)
    if value is None:
        raise ApiError(400, f"{name} is missing: give a whole number in [{low}, {high}]")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ApiError(400, f"{name} must be a whole number in [{low}, {high}], got {shown(value)}")
    return value


def number(
    body: dict[str, Any], name: str, low: float = -math.inf, high: float = math.inf, default: Any = None
) -> float:
    """Field ``name``: a finite number in ``[low, high]``."""
    value = body.get(name, default)
    where = f" in [{low:g}, {high:g}]" if math.isfinite(low) or math.isfinite(high) else ""
    if value is None:  # (absent, or JSON's null: an emptied box)
        raise ApiError(400, f"{name} is missing: give a number{where}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ApiError(400, f"{name} must be a number{where}, got {shown(value)}")
    out = float(value)
    if not math.isfinite(out) or not low <= out <= high:
        raise ApiError(400, f"{name} must be a finite number{where}, got {shown(value)}")
    return out


def action_value(body: dict[str, Any], name: str = "action") -> int | str:
    """Field ``name``: an action, by index (a whole number) or by name (a string); the policy
    checks which actions exist."""
    value = body.get(name)
    if value is None:
        raise ApiError(400, f"{name} is missing: give an action name or index")
    if isinstance(value, str) and len(value) <= 1000:
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    raise ApiError(400, f"{name} must be an action name or index, got {shown(value)}")


def node_value(body: dict[str, Any], name: str = "node") -> int:
    """Field ``name``: a node id (a whole number; the policy checks that it exists)."""
    value = body.get(name)
    if value is None:
        raise ApiError(400, f"{name} is missing: give a node id (a whole number)")
    if isinstance(value, bool) or not isinstance(value, int):
        raise ApiError(400, f"{name} must be a node id (a whole number), got {shown(value)}")
    return value


def observation(body: dict[str, Any], n_features: int, name: str = "observation") -> list[float]:
    """Field ``name``: a list of ``n_features`` finite numbers."""
    value = body.get(name)
    if value is None:
        raise ApiError(400, f"{name} is missing: give a list of {n_features} numbers (one per feature)")
    if not isinstance(value, list) or len(value) != n_features:
        raise ApiError(400, f"{name} must be a list of {n_features} numbers (one per feature), got {shown(value)}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ApiError(400, f"{name}[{i}] must be a finite number, got {shown(v)}")
        out.append(float(v))
    return out
