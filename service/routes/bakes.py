"""POST /v1/bakes, GET and DELETE /v1/bakes/{id}, and its progress as Server-Sent Events.

Server-Sent Events (`GET /v1/bakes/{id}/events`): `event: progress` with
`{"id", "status", "progress", "stage"}` whenever one of those changes, then one `event: end` whose data
is the finished bake (the same object as `GET /v1/bakes/{id}`), then the stream closes. Progress comes
from the job record, which every worker (local or on another machine) writes.
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from service import bakes
from service.context import ERRORS, BakeId, Ctx, Owner, ServiceContext
from service.events import watcher_for
from service.models import BakeCreate, BakePublic, BakeStatus, ErrorBody, RelightCreate
from service.tables import FINISHED

router = APIRouter(prefix="/v1", tags=["bakes"])


@router.post(
    "/bakes",
    status_code=202,
    response_model=BakePublic,
    summary="Queue a bake (or get the cached result of an identical one)",
    responses={
        200: {"model": BakePublic, "description": "cache hit: an identical bake succeeded before"},
        **ERRORS,
    },
)
def create_bake(body: BakeCreate, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    return _submitted(bakes.submit_bake(ctx, body, owner), response)


@router.post(
    "/bakes/{bake_id}/relight",
    status_code=202,
    response_model=BakePublic,
    summary="Bake a relit scene (other lights, emission or sky) reusing an earlier bake's geometry",
    responses={200: {"model": BakePublic, "description": "cache hit"}, 400: {"model": ErrorBody},
               404: {"model": ErrorBody}, 409: {"model": ErrorBody}, 413: {"model": ErrorBody},
               422: {"model": ErrorBody}},
)
def relight_bake(bake_id: BakeId, body: RelightCreate, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    return _submitted(bakes.submit_relight(ctx, bake_id, body, owner), response)


def _submitted(done: bakes.Submitted, response: Response) -> BakePublic:
    """A submitted bake or relight: 200 and the cached bake on a cache hit, else 202 with its Location."""
    if done.outcome == "cached":
        response.status_code = 200
        return bakes.bake_public(done.record, cached=True)
    response.headers["Location"] = f"/v1/bakes/{done.record.id}"
    return bakes.bake_public(done.record)


@router.get(
    "/bakes/{bake_id}",
    response_model=BakePublic,
    summary="A bake's status",
    responses={404: {"model": ErrorBody}},
)
def get_bake(bake_id: BakeId, ctx: Ctx, owner: Owner) -> BakePublic:
    return bakes.bake_public(bakes.bake_for(ctx, bake_id, owner))


@router.delete(
    "/bakes/{bake_id}",
    response_model=BakePublic,
    summary="Cancel a queued or running bake",
    responses={
        202: {
            "model": BakePublic,
            "description": "running: cancellation requested, it stops at its next batch",
        },
        404: {"model": ErrorBody},
        409: {"model": ErrorBody},
    },
)
def cancel_bake(bake_id: BakeId, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    rec, stopping = bakes.cancel_bake(ctx, bake_id, owner)
    if stopping:
        response.status_code = 202
    return bakes.bake_public(rec)


@router.get(
    "/bakes/{bake_id}/events",
    summary="Progress as Server-Sent Events",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "`event: progress` updates, then one `event: end` with the bake",
        },
        404: {"model": ErrorBody},
    },
)
async def bake_events(bake_id: BakeId, request: Request, ctx: Ctx, owner: Owner) -> StreamingResponse:
    await run_in_threadpool(bakes.bake_for, ctx, bake_id, owner)
    return StreamingResponse(
        _event_stream(ctx, bake_id, request),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


async def _event_stream(ctx: ServiceContext, bake_id: str, request: Request) -> AsyncIterator[str]:
    yield "retry: 2000\n\n"
    watcher = watcher_for(ctx.store)   # one database poll for all listeners (service/events.py)
    watcher.subscribe(bake_id)
    try:
        async for chunk in _events_from(watcher, bake_id, request):
            yield chunk
    finally:
        watcher.unsubscribe(bake_id)


async def _events_from(watcher, bake_id: str, request: Request) -> AsyncIterator[str]:
    last: tuple | None = None
    last_sent = time.monotonic()
    n = 0
    while True:
        rec = await watcher.next(bake_id)
        if rec is None:
            yield f"event: end\ndata: {json.dumps({'id': bake_id, 'status': 'missing'})}\n\n"
            return
        status = BakeStatus(rec.status)
        snapshot = (status, round(float(rec.progress or 0.0), 4), rec.stage)
        if snapshot != last:
            last = snapshot
            n += 1
            data = {"id": rec.id, "status": status.value, "progress": snapshot[1], "stage": rec.stage}
            yield f"id: {n}\nevent: progress\ndata: {json.dumps(data)}\n\n"
            last_sent = time.monotonic()
        if status in FINISHED:
            n += 1
            yield f"id: {n}\nevent: end\ndata: {bakes.bake_public(rec).model_dump_json()}\n\n"
            return
        if time.monotonic() - last_sent > 10:
            yield ": keep-alive\n\n"
            last_sent = time.monotonic()
        if await request.is_disconnected():
            return
