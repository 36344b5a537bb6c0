"""Viewer links: an operator asks for one; the 3D viewer opens it (by ticket, no token).

The viewer (``tubewatch viewer``) holds neither a token nor the signing secret: it hands the
ticket back in ``TICKET_HEADER`` and these routes check it (``backend.core.security``).
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse

from backend.api.deps import ContextDep, OperatorUser, SessionDep, TicketDep
from backend.core.db import get_or_404
from backend.models import Comparison
from backend.schemas import ViewerLinkPublic, ViewerSessionPublic
from backend.services.comparisons import artefact_of
from backend.services.viewer import viewer_file, viewer_link, viewer_session

router = APIRouter(tags=["dashboard"])


@router.post(
    "/comparisons/{comparison_id}/viewer-link", response_model=ViewerLinkPublic, status_code=201
)
def create_viewer_link(
    request: Request, ctx: ContextDep, session: SessionDep, token: OperatorUser, comparison_id: int
) -> ViewerLinkPublic:
    """A short-lived link to the 3D viewer for this comparison (409 until it is done)."""
    comparison = get_or_404(session, Comparison, comparison_id)
    artefact_of(session, comparison, "viewer")
    base = ctx.settings.viewer_url
    if base is None:  # the viewer beside the API, on its default port
        base = f"{request.url.scheme}://{request.url.hostname or '127.0.0.1'}:8080"
    return viewer_link(ctx, comparison, token.id, base.rstrip("/"))


@router.get("/viewer/session", response_model=ViewerSessionPublic)
def read_viewer_session(
    ctx: ContextDep, session: SessionDep, ticket: TicketDep
) -> ViewerSessionPublic:
    """For the viewer: the comparison a ticket (``X-Viewer-Ticket``) opens, with its anomalies."""
    return viewer_session(ctx, session, ticket)


@router.get("/viewer/viewer.npz", response_class=FileResponse)
def viewer_points(ctx: ContextDep, session: SessionDep, ticket: TicketDep) -> FileResponse:
    """For the viewer: the comparison's viewer NPZ (float32, segment-local), by ticket."""
    artefact, path = viewer_file(ctx, session, ticket.comparison_id)
    return FileResponse(
        path,
        media_type=artefact.media_type,
        headers={"X-Content-SHA256": artefact.sha256, "Cache-Control": "no-store"},
    )
