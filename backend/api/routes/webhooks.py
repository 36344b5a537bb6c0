"""Webhook endpoints (admin): register, list, enable/disable, the delivery log and replay."""

import sqlalchemy as sa
from fastapi import APIRouter, status

from backend.alarms.models import WebhookAttempt, WebhookEndpoint, WebhookMessage
from backend.alarms.rules import (
    DELIVER_TASK,
    checked_url,
    register_endpoint,
    replay,
    set_endpoint_enabled,
)
from backend.alarms.schemas import (
    AttemptPublic,
    DeliveriesPublic,
    DeliveryPublic,
    WebhookCreate,
    WebhookCreatedPublic,
    WebhookPublic,
    WebhooksPublic,
    WebhookUpdate,
)
from backend.api.deps import AdminUser, ContextDep, Id, Limit, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404, page
from backend.core.errors import ServiceError

router = APIRouter(prefix="/webhooks", tags=["webhooks"], route_class=BoundedRoute)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=WebhookCreatedPublic)
def create(
    ctx: ContextDep, session: SessionDep, token: AdminUser, data: WebhookCreate
) -> WebhookCreatedPublic:
    """Register a receiver; 422 when the SSRF guard refuses the URL (the reason is named)."""
    endpoint, secret = register_endpoint(
        session, data.url, data.secret, list(data.events), data.description,
        ctx.settings.webhook_allowed_hosts, token,
    )  # fmt: skip
    session.commit()
    return WebhookCreatedPublic(
        **WebhookPublic.model_validate(endpoint).model_dump(), secret=secret
    )


@router.get("", response_model=WebhooksPublic)
def list_all(
    session: SessionDep, _: AdminUser, skip: Skip = 0, limit: Limit = 100
) -> WebhooksPublic:
    rows, count = page(
        session, sa.select(WebhookEndpoint).order_by(WebhookEndpoint.id), skip, limit
    )
    return WebhooksPublic(data=[WebhookPublic.model_validate(e) for e in rows], count=count)


@router.get("/{endpoint_id}", response_model=WebhookPublic)
def read(session: SessionDep, _: AdminUser, endpoint_id: Id) -> WebhookPublic:
    return WebhookPublic.model_validate(get_or_404(session, WebhookEndpoint, endpoint_id))


@router.patch("/{endpoint_id}", response_model=WebhookPublic)
def update(
    ctx: ContextDep, session: SessionDep, _: AdminUser, endpoint_id: Id, data: WebhookUpdate
) -> WebhookPublic:
    """Change the URL (checked by the SSRF guard as at registration), the events, or enable /
    disable (disabling cancels its pending messages)."""
    endpoint = get_or_404(session, WebhookEndpoint, endpoint_id)
    if data.url is not None:
        endpoint.url = checked_url(data.url, ctx.settings.webhook_allowed_hosts)
    if data.events is not None:
        endpoint.events = sorted(set(data.events))
    if data.enabled is not None:
        set_endpoint_enabled(session, endpoint, data.enabled)
    session.commit()
    return WebhookPublic.model_validate(endpoint)


@router.delete("/{endpoint_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete(session: SessionDep, _: AdminUser, endpoint_id: Id) -> None:
    session.delete(get_or_404(session, WebhookEndpoint, endpoint_id))
    session.commit()


def _delivery(session: SessionDep, message: WebhookMessage) -> DeliveryPublic:
    log = session.scalars(
        sa.select(WebhookAttempt)
        .where(WebhookAttempt.message_id == message.id)
        .order_by(WebhookAttempt.id)
    ).all()
    public = DeliveryPublic.model_validate(message)
    public.log = [AttemptPublic.model_validate(a) for a in log]
    return public


@router.get("/{endpoint_id}/deliveries", response_model=DeliveriesPublic)
def deliveries(
    session: SessionDep, _: AdminUser, endpoint_id: Id, skip: Skip = 0, limit: Limit = 100
) -> DeliveriesPublic:
    """The endpoint's messages, newest first, each with its attempts (status codes, times)."""
    get_or_404(session, WebhookEndpoint, endpoint_id)
    query = (
        sa.select(WebhookMessage)
        .where(WebhookMessage.endpoint_id == endpoint_id)
        .order_by(WebhookMessage.id.desc())
    )
    rows, count = page(session, query, skip, limit)
    return DeliveriesPublic(data=[_delivery(session, m) for m in rows], count=count)


@router.post(
    "/{endpoint_id}/deliveries/{delivery_id}/replay",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=DeliveryPublic,
)
def replay_delivery(
    ctx: ContextDep, session: SessionDep, _: AdminUser, endpoint_id: Id, delivery_id: Id
) -> DeliveryPublic:
    """Send a delivered or failed message again (same webhook-id, same body)."""
    message = get_or_404(session, WebhookMessage, delivery_id)
    if message.endpoint_id != endpoint_id:
        raise ServiceError(404, f"delivery {delivery_id} is not one of webhook {endpoint_id}")
    replay(session, message)
    session.commit()
    ctx.celery.send_task(DELIVER_TASK, args=[message.id], queue=ctx.settings.queue_name)
    return _delivery(session, message)
