"""The running viewer lets nothing of viser out without a valid viewer link (HTTP and websocket),
and refuses share links from an admitted browser too."""

from __future__ import annotations

import asyncio
import contextlib
import time

import httpx
import msgspec
import pytest
import viser
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from tests.backend.stack import auth
from tests.frontend.conftest import Served

pytestmark = pytest.mark.slow
VISER_MARK = "Viser client"  # in the <meta name="description"> of viser's page
PROTOCOL = f"viser-v{viser.__version__}"


def _ticket(served: Served) -> str:
    r = httpx.post(
        f"{served.base}/api/v1/comparisons/{served.comparison['id']}/viewer-link",
        headers=auth(served.tokens["operator"]),
    )
    assert r.status_code == 201, r.text
    return r.json()["ticket"]


def _ws_status(url: str) -> int:
    async def attempt() -> int:
        try:
            async with connect(url, subprotocols=[PROTOCOL], open_timeout=10):  # type: ignore[list-item]
                return 101
        except InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(attempt())


def test_the_page_needs_a_valid_link(served: Served) -> None:
    forged = _ticket(served)[:-2] + "AA"
    for path in ("/", "/index.html", "/view/", f"/view/{forged}"):
        r = httpx.get(served.viewer_base + path)
        assert r.status_code in (403, 404), path
        assert VISER_MARK not in r.text, path
    r = httpx.get(f"{served.viewer_base}/view/{_ticket(served)}")
    assert r.status_code == 200 and VISER_MARK in r.text
    assert r.headers["referrer-policy"] == "no-referrer"  # the ticket stays out of Referer


def test_the_websocket_needs_a_valid_link(served: Served) -> None:
    ws = served.viewer_base.replace("http://", "ws://")
    forged = _ticket(served)[:-2] + "AA"
    assert _ws_status(f"{ws}/") == 404
    assert _ws_status(f"{ws}/view/{forged}") == 403
    assert _ws_status(f"{ws}/view/{_ticket(served)}") == 101


def test_an_admitted_browser_cannot_get_a_share_link(served: Served) -> None:
    ws = served.viewer_base.replace("http://", "ws://")
    log = served.processes[0].log  # serve's, where the viewer it started writes
    before = log.read_text(errors="replace").count("refused a share-link request")

    async def ask() -> list[bytes]:
        got: list[bytes] = []
        async with connect(
            f"{ws}/view/{_ticket(served)}", subprotocols=[PROTOCOL], max_size=None
        ) as c:  # type: ignore[list-item]
            await c.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
            end = time.monotonic() + 3
            while time.monotonic() < end:
                with contextlib.suppress(TimeoutError):
                    got.append(await asyncio.wait_for(c.recv(), 0.5))  # type: ignore[arg-type]
        return got

    messages = asyncio.run(ask())
    deadline = time.monotonic() + 10
    while log.read_text(errors="replace").count("refused a share-link request") == before:
        assert time.monotonic() < deadline, "the viewer never refused the request"
        time.sleep(0.2)
    assert not any(b"share.viser" in m for m in messages if isinstance(m, bytes))
