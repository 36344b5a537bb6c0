"""What the 3D viewer gets for a viewer link: the comparison, its anomalies, where its frame lies
in the tube, and the viewer artefact's file (the viewer computes nothing of its own)."""

from __future__ import annotations

from pathlib import Path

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
    stored_path,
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


def viewer_file(ctx: ServiceContext, session: Session, comparison_id: int) -> tuple[Artefact, Path]:
    """The viewer artefact of a finished comparison and where it is stored."""
    comparison = get_or_404(session, Comparison, comparison_id)
    artefact = artefact_of(session, comparison, "viewer")
    what = f"the viewer artefact of comparison {comparison.id}"
    return artefact, stored_path(ctx, artefact.path, what)


def viewer_session(
    ctx: ServiceContext, session: Session, ticket: VerifiedTicket
) -> ViewerSessionPublic:
    """The comparison a ticket opens, with its anomalies and the tube chainage of x = 0."""
    comparison = get_or_404(session, Comparison, ticket.comparison_id)
    artefact, path = viewer_file(ctx, session, comparison.id)
    segment = get_or_404(session, Segment, comparison.segment_id)
    tube = get_or_404(session, Tube, segment.tube_id)
    offset_m = float(read_origin(path)[0]) + comparison_file_to_tube_m(session, comparison)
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
