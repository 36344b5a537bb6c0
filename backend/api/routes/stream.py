"""The mover's stream (WebSocket), whole-bag uploads, and runs for the dashboard.

``/stream/mover``: docs/stream-protocol.md; the durability design is in
``backend.services.stream``.
``POST /tubes/{id}/runs``: a ROS bag replayed through the same journal, assembly and segmenting
path, in a background thread of this API process (the answer is 202 with the run id; progress
is ``GET /runs/{run_id}``). If the process stops mid-replay, posting the same bag again resumes
the run: its id is derived from the data.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from typing import Any

from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from backend.api.deps import (
    ContextDep,
    CurrentUser,
    Id,
    MoverUser,
    OperatorUser,
    RunId,
    RunsDep,
    SessionDep,
    authenticate_client,
)
from backend.api.edge import BoundedRoute, multipart_file_body
from backend.core.context import ServiceContext
from backend.core.db import get_or_404
from backend.core.errors import ServiceError
from backend.core.security import allows
from backend.models import Tube
from backend.services.exports import run_mcap
from backend.services.stream import (
    ACK_EVERY_FRAMES,
    BAG_SUFFIXES,
    RunIngest,
    RunRegistry,
    StreamRefusedError,
    check_run_owner,
    check_run_quota,
    list_run_states,
    read_bag,
    read_state,
    record_error,
    replay_bag,
    run_summary,
)
from backend.services.uploads import receive_upload
from tubewatch.scan.protocol import (
    EndOfRunFrame,
    ErrorCode,
    Frame,
    ProtocolError,
    RunHeaderFrame,
    StreamValidator,
    decode_frame,
    encode_ack,
    encode_error,
    encode_resume,
)

log = logging.getLogger(__name__)
router = APIRouter(tags=["stream"], route_class=BoundedRoute)

ACK_EVERY_BYTES = 8 * 1024 * 1024
ACK_EVERY_S = 0.5
"""A batch is journalled and acknowledged at whichever of these limits comes first."""
HEADER_TIMEOUT_S = 30.0


def _mover_token_id(ctx: ServiceContext, authorization: str | None, client: str) -> int:
    scheme, _, secret = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not secret.strip():
        raise StreamRefusedError(ErrorCode.UNAUTHORIZED, "missing bearer token")
    try:
        with ctx.sessions() as session:
            token = authenticate_client(ctx, session, secret.strip(), client)
    except ServiceError as err:  # throttled (429) or refused (401)
        code = ErrorCode.RATE_LIMITED if err.status_code == 429 else ErrorCode.UNAUTHORIZED
        raise StreamRefusedError(code, err.detail, retryable=err.status_code == 429) from err
    if not allows(token.role, ("mover",)):
        raise StreamRefusedError(
            ErrorCode.WRONG_ROLE, f"streaming needs the mover role; the token is {token.role}"
        )
    return token.id


class _Batch:
    """Frames received and checked but not yet journalled."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.raw: list[bytes] = []
        self.frames: list[Frame] = []
        self.bytes = 0
        self.started = 0.0

    def add(self, raw: bytes, frame: Frame) -> None:
        if not self.raw:
            self.started = time.monotonic()
        self.raw.append(raw)
        self.frames.append(frame)
        self.bytes += len(raw)

    def full(self) -> bool:
        return len(self.raw) >= ACK_EVERY_FRAMES or self.bytes >= ACK_EVERY_BYTES


class _Committer:
    """Journals and processes one batch in a thread while the next one is being received."""

    def __init__(self, websocket: WebSocket, run: RunIngest, runs: RunRegistry) -> None:
        self.websocket = websocket
        self.run = run
        self.runs = runs
        self.task: asyncio.Task[None] | None = None
        self.failed = False

    async def submit(self, batch: _Batch, validator: StreamValidator, *, ack: bool) -> None:
        await self.drain()  # one batch in flight at a time, so the journal stays in order
        if not batch.raw:
            return
        raw, frames, after = batch.raw, batch.frames, validator.state
        batch.clear()
        self.task = asyncio.create_task(self._commit(raw, frames, after, ack))

    async def _commit(self, raw: list[bytes], frames: list[Frame], after: Any, ack: bool) -> None:
        await asyncio.to_thread(self.run.commit, raw, frames, after)
        if ack:
            with contextlib.suppress(Exception):  # a dead link: the receive side notices
                await self.websocket.send_bytes(encode_ack(self.run.last_stored_sequence))

    async def drain(self) -> None:
        task, self.task = self.task, None
        if task is not None:
            try:
                await task
            except BaseException:
                self.failed = True
                # Rebuilt from the journal by the next connection.
                self.runs.forget(self.run.ctx, self.run.header.run_id)
                raise


@router.websocket("/stream/mover")
async def mover_stream(websocket: WebSocket) -> None:
    """One connection of a mover run: RUN_HEADER, RESUME, data frames and ACKs."""
    ctx: ServiceContext = websocket.app.state.ctx
    runs: RunRegistry = websocket.app.state.runs
    await websocket.accept()
    run: RunIngest | None = None
    try:
        client = websocket.client.host if websocket.client else "unknown"
        token_id = await run_in_threadpool(
            _mover_token_id, ctx, websocket.headers.get("authorization"), client
        )
        first = await asyncio.wait_for(websocket.receive(), HEADER_TIMEOUT_S)
        if first["type"] == "websocket.disconnect":
            return
        if first.get("bytes") is None:
            raise ProtocolError(ErrorCode.BAD_MAGIC, "a text message; frames are binary")
        opening = decode_frame(first["bytes"])
        if not isinstance(opening, RunHeaderFrame):
            raise ProtocolError(
                ErrorCode.OUT_OF_ORDER, f"{type(opening).__name__} before the RUN_HEADER"
            )
        header = opening.header
        with contextlib.ExitStack() as held:
            await asyncio.to_thread(held.enter_context, runs.lock(ctx, header.run_id))
            runs.connected.add(header.run_id)
            held.callback(runs.connected.discard, header.run_id)
            run = await asyncio.to_thread(runs.open, ctx, header, token_id)
            try:
                await _serve_run(websocket, run, runs)
            finally:
                # No store may outlive the lock: another process could take the run over.
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(run.wait_for_stores)
    except (StreamRefusedError, ProtocolError) as err:
        refusal = (
            err
            if isinstance(err, StreamRefusedError)
            else StreamRefusedError(err.code, err.message)
        )
        if not refusal.retryable:
            record_error(run, refusal)
        runs.metrics.refused(refusal.code)
        await _refuse(websocket, refusal)
    except (WebSocketDisconnect, TimeoutError):
        pass  # the mover reconnects and resumes; what was journalled stays
    except Exception:
        log.exception("stream of run %s failed", run.header.run_id if run else "?")
        if run is not None:
            runs.forget(ctx, run.header.run_id)  # rebuilt from the journal next time
        runs.metrics.refused(ErrorCode.SERVER_ERROR)
        await _refuse(
            websocket,
            StreamRefusedError(ErrorCode.SERVER_ERROR, "the server failed; resume", retryable=True),
        )


async def _serve_run(websocket: WebSocket, run: RunIngest, runs: RunRegistry) -> None:
    validator = run.new_connection_validator()
    if run.last_stored_sequence > 0:  # frames of this run were stored before (sequence 0: header)
        runs.metrics.resumes.inc()
    await websocket.send_bytes(encode_resume(run.last_stored_sequence))
    if run.ended:
        return
    batch = _Batch()
    committer = _Committer(websocket, run, runs)
    try:
        while True:
            timeout = None
            if batch.raw:
                timeout = max(0.0, ACK_EVERY_S - (time.monotonic() - batch.started))
            try:
                message = await asyncio.wait_for(websocket.receive(), timeout)
            except TimeoutError:
                await committer.submit(batch, validator, ack=True)
                continue
            if message["type"] == "websocket.disconnect":
                await committer.submit(batch, validator, ack=False)
                await committer.drain()  # durable now: the RESUME will say so
                return
            data = message.get("bytes")
            if data is None:
                raise ProtocolError(ErrorCode.BAD_MAGIC, "a text message; frames are binary")
            frame = decode_frame(data)
            if not validator.check(frame):
                continue  # a duplicate from a resend
            batch.add(data, frame)
            ended = isinstance(frame, EndOfRunFrame)
            if ended or batch.full():
                await committer.submit(batch, validator, ack=True)
            if ended:
                await committer.drain()
                runs.forget(run.ctx, run.header.run_id)
                with contextlib.suppress(TimeoutError, WebSocketDisconnect):
                    await asyncio.wait_for(websocket.receive(), 5.0)  # the mover's close
                return
    except ProtocolError:
        # What arrived before the bad frame is kept, and said to be kept.
        if not committer.failed:
            await committer.submit(batch, validator, ack=False)
            await committer.drain()
            with contextlib.suppress(Exception):
                await websocket.send_bytes(encode_ack(run.last_stored_sequence))
        raise


async def _refuse(websocket: WebSocket, err: StreamRefusedError) -> None:
    with contextlib.suppress(Exception):
        await websocket.send_bytes(encode_error(err.code, err.message, retryable=err.retryable))
        await websocket.close(code=4000 + int(err.code), reason=err.code.name)


# --- a whole bag over REST -------------------------------------------------------------


BAG_BODY = multipart_file_body()


@router.post("/tubes/{tube_id}/runs", status_code=202, openapi_extra=BAG_BODY)
async def upload_bag(
    request: Request,
    ctx: ContextDep,
    runs: RunsDep,
    session: SessionDep,
    token: MoverUser,
    tube_id: Id,
) -> JSONResponse:
    """Replay a ROS bag (multipart ``file``: ROS1 .bag, ROS2 .mcap or .db3) into the tube.

    The bag is read before anything is stored: a refused bag leaves nothing on disk.
    """
    get_or_404(session, Tube, tube_id)
    token_id = token.id
    session.close()  # the upload may take long; hold no connection meanwhile
    upload = await receive_upload(request, ctx.storage, ctx.settings)
    assert upload.temp_path is not None
    try:
        suffix = upload.temp_path.suffix
        if suffix not in BAG_SUFFIXES:
            raise ServiceError(
                422,
                f"unknown bag format in {upload.filename!r}: expected one of "
                f"{', '.join(BAG_SUFFIXES)}",
                problem="bad-bag",
            )
        bag, header = await run_in_threadpool(read_bag, upload.temp_path, tube_id, upload.filename)
        await run_in_threadpool(_may_start, ctx, header.run_id, token_id)
        stored = ctx.storage.put(upload.temp_path, "bags", suffix, upload.sha256)
    finally:
        upload.temp_path.unlink(missing_ok=True)
    runs.connected.add(header.run_id)
    threading.Thread(
        target=replay_bag, args=(ctx, runs, bag, header, token_id), daemon=True, name="bag-replay"
    ).start()
    return JSONResponse(
        {"run_id": header.run_id, "bag_sha256": stored.sha256, "status": "replaying"},
        status_code=202,
        headers={"Location": f"/api/v1/runs/{header.run_id}"},
    )


def _may_start(ctx: ServiceContext, run_id: str, token_id: int) -> None:
    """The bag's run may go on with this token (409), or start within its quota (429)."""
    state = read_state(ctx, run_id)
    try:
        if state is not None:
            check_run_owner(state, run_id, token_id)
        else:
            check_run_quota(ctx, token_id)
    except StreamRefusedError as err:
        if err.code == ErrorCode.RATE_LIMITED:
            raise ServiceError(429, err.message, problem="quota-exceeded") from err
        raise ServiceError(409, err.message, problem="run-of-another-token") from err


# --- runs ------------------------------------------------------------------------------


@router.get("/runs")
def list_runs(ctx: ContextDep, runs: RunsDep, _: OperatorUser) -> dict[str, Any]:
    """Every mover run this deployment has seen, newest first."""
    data = [run_summary(ctx, s, s["run_id"] in runs.connected) for s in list_run_states(ctx)]
    return {"data": data, "count": len(data)}


@router.get("/runs/{run_id}")
def read_run(ctx: ContextDep, runs: RunsDep, token: CurrentUser, run_id: RunId) -> dict[str, Any]:
    """One run: what was stored, which segments were left partial and why (``warning``).
    Operators read every run; a mover token reads the runs it streamed."""
    try:
        state = read_state(ctx, run_id)
    except ValueError:
        state = None
    own = state is not None and state.get("token_id") == token.id
    if not allows(token.role, ("operator",)) and not own:
        raise ServiceError(
            403,
            f"this needs the operator or admin role, or the run's own mover token; "
            f"the token is {token.role} and did not stream this run",
            problem="wrong-role",
        )
    if state is None:
        raise ServiceError(404, f"run {run_id!r} does not exist")
    return run_summary(ctx, state, run_id in runs.connected)


@router.get("/runs/{run_id}/export.mcap", response_class=FileResponse)
def export_run(ctx: ContextDep, _: OperatorUser, run_id: RunId) -> FileResponse:
    """The run as MCAP for Foxglove: ROS 2 ``sensor_msgs/msg/LaserScan`` on /scan,
    ``nav_msgs/msg/Odometry`` on /odom (chainage as x) and the mount on /tf_static."""
    made = run_mcap(ctx, run_id)
    return FileResponse(
        made.path,
        media_type="application/octet-stream",
        filename=f"{run_id}.mcap",
        background=BackgroundTask(made.path.unlink, missing_ok=True) if made.temporary else None,
    )
