"""Viewer links: an operator asks for one; the 3D viewer opens it (by ticket, no token).

The viewer (``tubewatch viewer``) holds neither a token nor the signing secret: it hands the
ticket back in ``TICKET_HEADER`` and these routes check it (``backend.core.security``).
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse, Response

from backend.api.deps import ContextDep, Id, OperatorUser, SessionDep, TicketDep
from backend.api.edge import BoundedRoute
from backend.api.stored import stored_file_response
from backend.core.db import get_or_404
from backend.models import Comparison
from backend.schemas import ViewerLinkPublic, ViewerSessionPublic
from backend.services.comparisons import artefact_of
from backend.services.viewer import viewer_file, viewer_link, viewer_session

router = APIRouter(tags=["dashboard"], route_class=BoundedRoute)


@router.post(
    "/comparisons/{comparison_id}/viewer-link", response_model=ViewerLinkPublic, status_code=201
)
def create_viewer_link(
    ctx: ContextDep, session: SessionDep, token: OperatorUser, comparison_id: Id
) -> ViewerLinkPublic:
    """A short-lived link to the 3D viewer for this comparison (409 until it is done)."""
    comparison = get_or_404(session, Comparison, comparison_id)
    artefact_of(session, comparison, "viewer")
    # From the settings only: a Host header is the client's to choose.
    return viewer_link(ctx, comparison, token.id, ctx.settings.viewer_base_url)


@router.get("/viewer/session", response_model=ViewerSessionPublic)
def read_viewer_session(
    ctx: ContextDep, session: SessionDep, ticket: TicketDep
) -> ViewerSessionPublic:
    """For the viewer: the comparison a ticket (``X-Viewer-Ticket``) opens, with its anomalies."""
    return viewer_session(ctx, session, ticket)


@router.get("/viewer/viewer.npz", response_class=FileResponse)
def viewer_points(ctx: ContextDep, session: SessionDep, ticket: TicketDep) -> Response:
    """For the viewer: the comparison's viewer NPZ (float32, segment-local), by ticket."""
    artefact, what = viewer_file(session, ticket.comparison_id)
    return stored_file_response(
        ctx,
        artefact.path,
        what,
        media_type=artefact.media_type,
        headers={"X-Content-SHA256": artefact.sha256, "Cache-Control": "no-store"},
    )
