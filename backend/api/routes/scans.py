"""One scan and its file."""

from fastapi import APIRouter
from fastapi.responses import FileResponse, Response

from backend.api.deps import ContextDep, Id, OperatorUser, SessionDep
from backend.api.edge import BoundedRoute
from backend.api.stored import stored_file_response
from backend.core.db import get_or_404
from backend.models import Scan, Segment
from backend.schemas import ScanPublic
from backend.services.scans import scan_public

router = APIRouter(prefix="/scans", tags=["scans"], route_class=BoundedRoute)


@router.get("/{scan_id}", response_model=ScanPublic)
def read(session: SessionDep, _: OperatorUser, scan_id: Id) -> ScanPublic:
    scan = get_or_404(session, Scan, scan_id)
    return scan_public(scan, get_or_404(session, Segment, scan.segment_id))


@router.get("/{scan_id}/file", response_class=FileResponse)
def download(ctx: ContextDep, session: SessionDep, _: OperatorUser, scan_id: Id) -> Response:
    """The uploaded file as stored (its sha256 is the scan's)."""
    scan = get_or_404(session, Scan, scan_id)
    return stored_file_response(
        ctx,
        scan.path,
        f"scan {scan.id}",
        media_type="application/octet-stream",
        filename=f"scan-{scan.id}.{scan.format}",
        headers={"X-Content-SHA256": scan.sha256},
    )
