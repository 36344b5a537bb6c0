"""The viewer's pieces that need no API: share links refused, link paths, the anomaly list."""

from __future__ import annotations

import asyncio
import logging
import time

import msgspec
import pytest
import viser
from websockets.asyncio.client import connect

from frontend.gate import ticket_of
from frontend.viewer import ShareRefusingServer, anomaly_label


def test_a_share_link_request_from_a_client_is_refused(caplog: pytest.LogCaptureFixture) -> None:
    server = ShareRefusingServer(host="127.0.0.1", port=0, verbose=False)
    try:

        async def ask() -> None:
            async with connect(
                f"ws://127.0.0.1:{server.get_port()}/",
                subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            ) as ws:
                # What viser's share button sends: a msgpack {"type": "ShareUrlRequest"}.
                await ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
                await asyncio.sleep(0.5)

        with caplog.at_level(logging.WARNING, logger="tubewatch.viewer"):
            asyncio.run(ask())
            deadline = time.monotonic() + 10
            while "refused a share-link request" not in caplog.text:
                assert time.monotonic() < deadline, "the request never reached the refusal"
                time.sleep(0.1)
        assert server._share_tunnel is None, "no tunnel to the public share server"
        assert server.request_share_url() is None
    finally:
        server.stop()


def test_ticket_of_reads_only_view_paths() -> None:
    t = "v1.12.1900000000.3.EbfXOYOxe0ZHqu4kmE8VJ1O5B-L_JjvuriESjhkMGqQ"
    assert ticket_of(f"/view/{t}") == t
    assert ticket_of(f"/view/{t}/?darkMode") == t
    assert ticket_of("/") is None
    assert ticket_of("/view/") is None
    assert ticket_of(f"/view/{t}/../x") is None
    assert ticket_of(f"/other/{t}") is None


def test_anomaly_label_names_kind_chainage_size_and_deviation() -> None:
    a = {
        "index": 3,
        "kind": "appeared",
        "chainage_m": 1011.8,
        "bbox_min": [0.0, 0.0, 0.0],
        "bbox_max": [0.1, 0.08, 0.1],
        "max_deviation_m": 0.1034,
    }
    assert anomaly_label(a) == "#3 appeared | 1011.80 m | 10 x 8 x 10 cm | 103 mm"
