"""An anomaly and its review by an operator."""

from fastapi import APIRouter

from backend.api.deps import Id, OperatorUser, SessionDep
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404
from backend.models import Anomaly
from backend.schemas import AnomalyPublic, AnomalyReview
from backend.services.comparisons import review_anomaly

router = APIRouter(prefix="/anomalies", tags=["anomalies"], route_class=BoundedRoute)


@router.get("/{anomaly_id}", response_model=AnomalyPublic)
def read(session: SessionDep, _: OperatorUser, anomaly_id: Id) -> AnomalyPublic:
    return AnomalyPublic.model_validate(get_or_404(session, Anomaly, anomaly_id))


@router.patch("/{anomaly_id}", response_model=AnomalyPublic)
def review(
    session: SessionDep, token: OperatorUser, anomaly_id: Id, data: AnomalyReview
) -> AnomalyPublic:
    """Set the review status (new, acknowledged, false_positive, resolved) and who set it."""
    anomaly = get_or_404(session, Anomaly, anomaly_id)
    review_anomaly(anomaly, data, token)
    session.commit()
    return AnomalyPublic.model_validate(anomaly)
