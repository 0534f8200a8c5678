"""One error shape everywhere: `{"detail": {"code": "...", "message": "..."}}`.

Routes raise `ApiError`; service.bakes and service.limits raise `BakeError`s (defined here), which
carry no HTTP status: the handler maps their kind (`BAKE_ERROR_STATUS`: NotFound 404, Invalid 422,
Conflict 409, TooLarge 413, QueueFull 429 with Retry-After). The
handlers installed by `install_error_handlers` turn these, FastAPI's HTTPException, request
validation errors (422) and any unexpected exception (500, which is a bug) into that body.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, MutableMapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("probebake.service")

_DEFAULT_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "queue_full",
    501: "not_implemented",
    503: "unavailable",
}


class BakeError(Exception):
    """A request the service refuses: `code` (machine-readable) and `message` (for a person)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


class NotFound(BakeError):
    """No such scene or bake (or not the caller's)."""


class Invalid(BakeError):
    """The request cannot be baked as asked (a setting, a volume, too many probes)."""


class Conflict(BakeError):
    """The bake is in a state that does not allow this (finished, not ready)."""


class QueueFull(BakeError):
    """Too many queued bakes; `retry_after_s` is the expected wait."""

    def __init__(self, code: str, message: str, retry_after_s: int):
        super().__init__(code, message)
        self.retry_after_s = retry_after_s


class TooLarge(BakeError):
    """The bake would pass a resource budget (its estimated peak memory)."""


# the HTTP status of each kind of BakeError (the one place it is decided)
BAKE_ERROR_STATUS: dict[type[BakeError], int] = {NotFound: 404, Invalid: 422, Conflict: 409, TooLarge: 413,
                                                 QueueFull: 429}


class ApiError(Exception):
    def __init__(self, status_code: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status_code = status_code
        self.code = code
        self.message = message
        self.headers = headers or {}


def error_body(code: str, message: str) -> dict:
    return {"detail": {"code": code, "message": message}}


def not_found(what: str, ident: str) -> ApiError:
    return ApiError(404, "not_found", f"no {what} with id {ident!r}")


def _is_type_tag(part: object) -> bool:
    """pydantic's names of union members in error locations, e.g. `list[VolumeSpec]`, `literal['auto']`."""
    return isinstance(part, str) and ("[" in part or part.startswith("function-"))


def _location(loc: tuple | list) -> str:
    out = ""
    for p in loc:
        if p == "body" or _is_type_tag(p):
            continue
        p = str(p)
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


def clean_errors(errors: Sequence[Mapping[str, Any]]) -> list[dict]:
    """Drop the 'should be auto' branch of a failed `"auto" | [VolumeSpec]` union when the list branch
    has a more useful error, and give every error a readable location."""
    has_detail = {_location(e.get("loc", ())) for e in errors if e.get("type") != "literal_error"}
    out = []
    for e in errors:
        where = _location(e.get("loc", ()))
        tagged = any(_is_type_tag(p) for p in e.get("loc", ()))
        if e.get("type") == "literal_error" and tagged and any(h.startswith(where) for h in has_detail - {where}):
            continue
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        out.append({"loc": where, "msg": msg, "type": str(e.get("type", ""))})
    return out or [{"loc": "body", "msg": "invalid request", "type": "value_error"}]


def validation_message(errors: Sequence[Mapping[str, Any]]) -> str:
    """A one-paragraph summary of pydantic errors, e.g. `volumes[0]: resolution must be >= 2 ...`."""
    cleaned = clean_errors(errors)
    lines = [f"{e['loc']}: {e['msg']}" for e in cleaned[:5]]
    if len(cleaned) > 5:
        lines.append(f"... and {len(cleaned) - 5} more")
    return "; ".join(lines)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(app: FastAPI, scope: MutableMapping[str, Any]) -> list[str]:
    """Every method some route of `app` answers at this request's path (Starlette's 405 names only
    the first matching route's)."""
    from starlette.routing import Match

    allowed = []
    for method in _METHODS:
        probe = {**scope, "method": method}
        if any(route.matches(probe)[0] == Match.FULL for route in app.router.routes):
            allowed.append(method)
    return allowed


def validation_code(errors: list[dict]) -> str:
    """`settings_invalid` when every error is in a bake's `settings` (the code the renderer's own
    check gave before the settings had a schema), else `validation_error`."""
    where = [e["loc"] for e in clean_errors(errors)]
    if where and all(w == "settings" or w.startswith("settings.") for w in where):
        return "settings_invalid"
    return "validation_error"


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(error_body(exc.code, exc.message), status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(BakeError)
    async def _bake_error(_request: Request, exc: BakeError) -> JSONResponse:
        status = next((code for kind, code in BAKE_ERROR_STATUS.items() if isinstance(exc, kind)), 400)
        headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, QueueFull) else None
        return JSONResponse(error_body(exc.code, exc.message), status_code=status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail
        headers = dict(getattr(exc, "headers", None) or {})
        if isinstance(detail, dict) and "code" in detail and "message" in detail:
            body = {"detail": {"code": str(detail["code"]), "message": str(detail["message"])}}
        else:
            body = error_body(_DEFAULT_CODES.get(exc.status_code, f"http_{exc.status_code}"), str(detail))
        if exc.status_code == 405:  # Starlette names only the first matching route's methods
            allowed = allowed_methods(request.app, request.scope)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
                body["detail"]["message"] = f"{request.method} is not allowed here; allowed: {headers['Allow']}"
        return JSONResponse(body, status_code=exc.status_code, headers=headers or None)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        body = error_body(validation_code(errors), validation_message(errors))
        body["detail"]["errors"] = clean_errors(errors)[:50]
        return JSONResponse(body, status_code=422)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error (a bug): %s", exc)
        return JSONResponse(error_body("internal_error", f"internal error: {type(exc).__name__}"), status_code=500)
