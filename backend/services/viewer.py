"""What the 3D viewer gets for a viewer link: the comparison, its anomalies, where its frame lies
in the tube, and the viewer artefact's file (the viewer computes nothing of its own)."""

from __future__ import annotations

from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.db import get_or_404
from backend.core.security import VerifiedTicket, sign_ticket
from backend.models import Artefact, Comparison, Segment, Tube
from backend.schemas import ViewerLinkPublic, ViewerSessionPublic
from backend.services.comparisons import (
    anomalies_of,
    artefact_of,
    comparison_public,
    stored_copy,
)
from backend.services.reports import comparison_file_to_tube_m
from backend.services.tubes import segment_public
from tubewatch.io.viewer import read_origin


def viewer_link(
    ctx: ServiceContext, comparison: Comparison, token_id: int, viewer_base: str
) -> ViewerLinkPublic:
    """A signed, short-lived link to the viewer for one comparison and one operator token."""
    ticket, expires_at = sign_ticket(ctx.settings, comparison.id, token_id)
    return ViewerLinkPublic(
        comparison_id=comparison.id,
        url=f"{viewer_base}/view/{ticket}",
        ticket=ticket,
        expires_at=expires_at,
    )


def viewer_file(session: Session, comparison_id: int) -> tuple[Artefact, str]:
    """The viewer artefact of a finished comparison, and what to call it in a 404."""
    comparison = get_or_404(session, Comparison, comparison_id)
    artefact = artefact_of(session, comparison, "viewer")
    return artefact, f"the viewer artefact of comparison {comparison.id}"


def viewer_session(
    ctx: ServiceContext, session: Session, ticket: VerifiedTicket
) -> ViewerSessionPublic:
    """The comparison a ticket opens, with its anomalies and the tube chainage of x = 0."""
    comparison = get_or_404(session, Comparison, ticket.comparison_id)
    artefact, what = viewer_file(session, comparison.id)
    segment = get_or_404(session, Segment, comparison.segment_id)
    tube = get_or_404(session, Tube, segment.tube_id)
    with stored_copy(ctx, artefact.path, what) as path:
        origin_x = float(read_origin(path)[0])
    offset_m = origin_x + comparison_file_to_tube_m(session, comparison)
    return ViewerSessionPublic(
        tube_name=tube.name,
        segment=segment_public(session, segment),
        comparison=comparison_public(session, comparison),
        anomalies=anomalies_of(session, comparison.id),
        chainage_offset_m=offset_m,
        envelope=((comparison.params or {}).get("tube") or {}).get("envelope"),
        viewer_sha256=artefact.sha256,
        expires_at=ticket.expires_at,
    )
