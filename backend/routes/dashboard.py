"""The operators' dashboard: its page, reports of a comparison and signed links to the 3D viewer.

The page (``frontend/static``, served at /dashboard/) is static; it reads everything through the
API with the operator's bearer token. The 3D viewer (``tubewatch viewer``, viser) has no login
of its own, so it shows a comparison only to a browser holding a *viewer link*: a ticket this
API signs (HMAC-SHA256 with a server secret) for one comparison and one operator token, valid
for a few minutes. The viewer holds neither the secret nor a token: it hands the ticket back
(``X-Viewer-Ticket``) and the API checks it (signature, expiry, token not revoked) before it
returns the comparison or its points.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
import time
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request, Response
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.orm import Session
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.auth import allows
from backend.context import ServiceContext
from backend.deps import ContextDep, OperatorUser, SessionDep
from backend.models import Anomaly, ApiToken, Comparison, Scan, Segment, Tube
from backend.reports import (
    DeviationProfile,
    ReportContext,
    anomalies_csv,
    comparison_pdf,
    deviation_profile,
    file_to_tube_m,
    viewer_chainage_offset_m,
)
from backend.schemas import AnomalyPublic, ComparisonPublic, SegmentPublic
from backend.services import (
    ServiceError,
    artefact_of,
    comparison_public,
    get_or_404,
    segment_public,
    stored_path,
)

STATIC_DIR = Path(__file__).resolve().parents[2] / "frontend" / "static"
TICKET_HEADER = "X-Viewer-Ticket"
_TICKET = re.compile(r"v1\.(\d{1,12})\.(\d{1,12})\.(\d{1,12})\.([A-Za-z0-9_-]{43})")

router = APIRouter(tags=["dashboard"])


class ViewerSettings(BaseSettings):
    """Viewer links (env prefix TUBEWATCH_); belongs in ``backend.settings.Settings``."""

    model_config = SettingsConfigDict(env_prefix="TUBEWATCH_", extra="ignore")

    viewer_url: str | None = None
    """Public base URL of ``tubewatch viewer``; default: the API's host name, port 8080."""
    viewer_secret: str | None = Field(default=None, min_length=32)
    """HMAC key of viewer links; default: generated once into the data directory."""
    viewer_link_ttl_s: int = Field(default=600, ge=10, le=24 * 3600)


@lru_cache
def viewer_settings() -> ViewerSettings:
    return ViewerSettings()


class ViewerLinkPublic(BaseModel):
    comparison_id: int
    url: str = Field(description="Open this in a browser (or an iframe): the 3D viewer.")
    ticket: str
    expires_at: datetime


class ViewerSessionPublic(BaseModel):
    """What the viewer needs besides the points (``GET /viewer/viewer.npz``)."""

    tube_name: str
    segment: SegmentPublic
    comparison: ComparisonPublic
    anomalies: list[AnomalyPublic]
    chainage_offset_m: float = Field(description="Tube chainage of the viewer frame's x = 0.")
    envelope: dict[str, Any] | None = Field(description="params.tube.envelope, or None.")
    viewer_sha256: str
    expires_at: datetime


class DeviationProfilePublic(BaseModel):
    comparison_id: int
    bin_m: float
    threshold_mm: float
    chainage_m: list[float]
    comparison_max_mm: list[float | None]
    comparison_p95_mm: list[float | None]
    reference_max_mm: list[float | None]
    reference_p95_mm: list[float | None]
    points: int


# --- viewer tickets ---------------------------------------------------------------------


_secrets: dict[Path, bytes] = {}


def _secret(ctx: ServiceContext) -> bytes:
    """The HMAC key: TUBEWATCH_VIEWER_SECRET, else a random key kept in the data directory
    (shared by every API process of a deployment, as the data directory is)."""
    configured = viewer_settings().viewer_secret
    if configured:
        return configured.encode("utf-8")
    path = ctx.settings.data_path / "secrets" / "viewer-link.key"
    if path not in _secrets:
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            temp = path.with_name(f".{secrets.token_hex(8)}.tmp")
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32))
            try:
                os.link(temp, path)  # atomic and never overwrites: the first process wins
            except FileExistsError:
                pass
            finally:
                temp.unlink()
        _secrets[path] = path.read_text().strip().encode("ascii")
    return _secrets[path]


def _signature(key: bytes, payload: str) -> str:
    digest = hmac.new(key, f"tubewatch-viewer-link.{payload}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")


def sign_ticket(ctx: ServiceContext, comparison_id: int, token_id: int) -> tuple[str, int]:
    """A viewer ticket for one comparison and the token that asked; returns it and its expiry
    (Unix seconds)."""
    expires = int(time.time()) + viewer_settings().viewer_link_ttl_s
    payload = f"v1.{comparison_id}.{expires}.{token_id}"
    return f"{payload}.{_signature(_secret(ctx), payload)}", expires


class VerifiedTicket(BaseModel):
    comparison_id: int
    token_id: int
    expires_at: datetime


def verify_ticket(ctx: ServiceContext, session: Session, ticket: str) -> VerifiedTicket:
    """The ticket's claims; 401 when it is malformed, forged, expired or its token revoked."""
    refused = ServiceError(
        401, "viewer link invalid or expired: open the viewer from the dashboard"
    )
    match = _TICKET.fullmatch(ticket.strip())
    if match is None:
        raise refused
    cid, expires, tid, signature = match.groups()
    expected = _signature(_secret(ctx), f"v1.{cid}.{expires}.{tid}")
    if not hmac.compare_digest(signature, expected) or int(expires) < time.time():
        raise refused
    token = session.get(ApiToken, int(tid))
    if token is None or token.revoked_at is not None or not allows(token.role, ("operator",)):
        raise refused
    return VerifiedTicket(
        comparison_id=int(cid),
        token_id=int(tid),
        expires_at=datetime.fromtimestamp(int(expires), UTC),
    )


def _ticket_dep(
    ctx: ContextDep,
    session: SessionDep,
    ticket: Annotated[str | None, Header(alias=TICKET_HEADER)] = None,
) -> VerifiedTicket:
    if not ticket:
        raise ServiceError(401, f"missing {TICKET_HEADER}: open the viewer from the dashboard")
    return verify_ticket(ctx, session, ticket)


TicketDep = Annotated[VerifiedTicket, Depends(_ticket_dep)]


def _viewer_base(request: Request) -> str:
    configured = viewer_settings().viewer_url
    if configured:
        return configured.rstrip("/")
    return f"{request.url.scheme}://{request.url.hostname or '127.0.0.1'}:8080"


def _file_to_tube(session: Session, comparison: Comparison) -> float:
    segment = get_or_404(session, Segment, comparison.segment_id)
    reference = get_or_404(session, Scan, comparison.reference_scan_id)
    return file_to_tube_m(
        segment.chainage_start_m,
        segment.chainage_end_m,
        (reference.bbox_min[0], reference.bbox_max[0]),
    )


def _anomalies(session: Session, comparison_id: int) -> list[AnomalyPublic]:
    rows = session.scalars(
        sa.select(Anomaly).where(Anomaly.comparison_id == comparison_id).order_by(Anomaly.index)
    )
    return [AnomalyPublic.model_validate(a) for a in rows]


# --- routes -----------------------------------------------------------------------------


@router.post(
    "/comparisons/{comparison_id}/viewer-link", response_model=ViewerLinkPublic, status_code=201
)
def viewer_link(
    request: Request, ctx: ContextDep, session: SessionDep, token: OperatorUser, comparison_id: int
) -> ViewerLinkPublic:
    """A short-lived link to the 3D viewer for this comparison (409 until it is done)."""
    artefact_of(session, get_or_404(session, Comparison, comparison_id), "viewer")
    ticket, expires = sign_ticket(ctx, comparison_id, token.id)
    return ViewerLinkPublic(
        comparison_id=comparison_id,
        url=f"{_viewer_base(request)}/view/{ticket}",
        ticket=ticket,
        expires_at=datetime.fromtimestamp(expires, UTC),
    )


@router.get("/viewer/session", response_model=ViewerSessionPublic)
def viewer_session(ctx: ContextDep, session: SessionDep, ticket: TicketDep) -> ViewerSessionPublic:
    """For the viewer: the comparison a ticket (``X-Viewer-Ticket``) opens, with its anomalies."""
    comparison = get_or_404(session, Comparison, ticket.comparison_id)
    artefact = artefact_of(session, comparison, "viewer")
    path = stored_path(ctx, artefact.path, f"the viewer artefact of comparison {comparison.id}")
    segment = get_or_404(session, Segment, comparison.segment_id)
    tube = get_or_404(session, Tube, segment.tube_id)
    return ViewerSessionPublic(
        tube_name=tube.name,
        segment=segment_public(session, segment),
        comparison=comparison_public(session, comparison),
        anomalies=_anomalies(session, comparison.id),
        chainage_offset_m=viewer_chainage_offset_m(path, _file_to_tube(session, comparison)),
        envelope=((comparison.params or {}).get("tube") or {}).get("envelope"),
        viewer_sha256=artefact.sha256,
        expires_at=ticket.expires_at,
    )


@router.get("/viewer/viewer.npz", response_class=FileResponse)
def viewer_points(ctx: ContextDep, session: SessionDep, ticket: TicketDep) -> FileResponse:
    """For the viewer: the comparison's viewer NPZ (float32, segment-local), by ticket."""
    comparison = get_or_404(session, Comparison, ticket.comparison_id)
    artefact = artefact_of(session, comparison, "viewer")
    return FileResponse(
        stored_path(ctx, artefact.path, f"the viewer artefact of comparison {comparison.id}"),
        media_type=artefact.media_type,
        headers={"X-Content-SHA256": artefact.sha256, "Cache-Control": "no-store"},
    )


def _profile(ctx: ServiceContext, session: Session, comparison: Comparison, bin_m: float) -> Any:
    artefact = artefact_of(session, comparison, "viewer")
    path = stored_path(ctx, artefact.path, f"the viewer artefact of comparison {comparison.id}")
    return deviation_profile(
        path, artefact.sha256, _file_to_tube(session, comparison), comparison.threshold_m, bin_m
    )


@router.get("/comparisons/{comparison_id}/deviation-profile", response_model=DeviationProfilePublic)
def deviation_along_chainage(
    ctx: ContextDep,
    session: SessionDep,
    _: OperatorUser,
    comparison_id: int,
    bin_m: Annotated[float, Query(gt=0.01, le=100.0)] = 0.25,
) -> DeviationProfilePublic:
    """|deviation| of both clouds per chainage bin (max and 95th percentile, mm)."""
    profile: DeviationProfile = _profile(
        ctx, session, get_or_404(session, Comparison, comparison_id), bin_m
    )
    return DeviationProfilePublic(comparison_id=comparison_id, **profile.__dict__)


@router.get("/comparisons/{comparison_id}/tube-profile")
def tube_profile(
    ctx: ContextDep, session: SessionDep, _: OperatorUser, comparison_id: int
) -> dict[str, Any]:
    """The tube's per-step profiles (diameter, gradient, ...) with chainage in the tube's."""
    comparison = get_or_404(session, Comparison, comparison_id)
    profile = _tube_json(ctx, session, comparison, required=True)
    return {"comparison_id": comparison_id, **profile}


@router.get("/comparisons/{comparison_id}/report.csv", response_class=Response)
def report_csv(session: SessionDep, _: OperatorUser, comparison_id: int) -> Response:
    """The comparison's anomalies with their review, one row each."""
    get_or_404(session, Comparison, comparison_id)
    return Response(
        anomalies_csv(_anomalies(session, comparison_id)),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="comparison-{comparison_id}.csv"'},
    )


@router.get("/comparisons/{comparison_id}/report.pdf", response_class=Response)
def report_pdf(
    ctx: ContextDep, session: SessionDep, _: OperatorUser, comparison_id: int
) -> Response:
    """A PDF: registration quality, anomalies, deviation along chainage, tube profiles."""
    comparison = get_or_404(session, Comparison, comparison_id)
    segment = get_or_404(session, Segment, comparison.segment_id)
    profile, tube_profile = None, None
    if comparison.status == "done":
        profile = _profile(ctx, session, comparison, 0.25)
        tube_profile = _tube_json(ctx, session, comparison)
    report = ReportContext(
        tube_name=get_or_404(session, Tube, segment.tube_id).name,
        segment=segment_public(session, segment),
        comparison=comparison_public(session, comparison),
        anomalies=_anomalies(session, comparison_id),
        profile=profile,
        tube_profile=tube_profile,
    )
    return Response(
        comparison_pdf(report),
        media_type="application/pdf",
        headers={"Content-Disposition": f'attachment; filename="comparison-{comparison_id}.pdf"'},
    )


def _tube_json(
    ctx: ServiceContext, session: Session, comparison: Comparison, *, required: bool = False
) -> Any:
    """The comparison's tube artefact, its chainages shifted to the tube's (or None)."""
    import json

    try:
        artefact = artefact_of(session, comparison, "tube")
    except ServiceError:
        if required:
            raise
        return None
    data = json.loads(stored_path(ctx, artefact.path, "the tube artefact").read_text())
    shift = _file_to_tube(session, comparison)
    data["chainage_m"] = [None if v is None else v + shift for v in data.get("chainage_m", [])]
    return data


# --- the page ---------------------------------------------------------------------------

PAGE_HEADERS = [
    (
        b"content-security-policy",
        b"default-src 'self'; img-src 'self' data: blob:; "
        b"frame-src http: https:; object-src 'none'; base-uri 'none'; form-action 'self'",
    ),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-cache"),
]


class _WithHeaders:
    """An ASGI wrapper adding fixed headers to every response of the wrapped app."""

    def __init__(self, app: ASGIApp, headers: list[tuple[bytes, bytes]]) -> None:
        self.app, self.headers = app, headers

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *self.headers]
            await send(message)

        await self.app(scope, receive, send_with_headers)


def mount_dashboard(app: FastAPI) -> None:
    """Serve the dashboard page at /dashboard/ (plain files, no build step, no CDN)."""
    static = StaticFiles(directory=STATIC_DIR, html=True, check_dir=False)
    app.mount("/dashboard", _WithHeaders(static, PAGE_HEADERS), name="dashboard")
