"""``tubewatch viewer``: the operators' 3D view of a comparison (viser), reading from the API.

One process serves every comparison: a browser opens ``/view/<ticket>`` (a viewer link from the
dashboard), the gate (``frontend.gate``) lets it through only with a ticket the API accepts,
and the viewer builds that browser's scene alone from what the API returns for the ticket:
reference blue, comparison green, anomaly points red (the seed paper's Fig. 15), boxes around
the anomalies, chainage labels, the clearance envelope, and a deviation colouring on a fixed
scale. Nothing is put in viser's shared scene, so a browser without a ticket sees no points.
Points go to the browser as float32 in the segment-local frame (viser's float16 default loses
centimetres tens of metres from the origin); large clouds are thinned for the overview and
kept whole around anomalies.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

import httpx
import numpy as np
import viser

from frontend.api import TicketRefusedError, ViewerApi, ViewerData
from frontend.gate import Gate, origin_of, ticket_of
from frontend.scene import (
    BLUE,
    BOX,
    ENVELOPE,
    GREEN,
    RED,
    Cloud,
    box_edges,
    camera_for_box,
    camera_for_overview,
    camera_from_above,
    chainage_ticks,
    colour_bar_html,
    deviation_colours,
    envelope_outline,
    level_of_detail,
)
from tubewatch.io.viewer import TICKET_HEADER

log = logging.getLogger("tubewatch.viewer")

DEFAULT_OVERVIEW_POINTS = 400_000
"""Points of the overview, both clouds together; anomaly surroundings come on top, whole."""
POINT_SIZE_M = 0.012
ANOMALY_POINT_SIZE_M = 0.04
LAYERS_MODE, DEVIATION_MODE = "Fig. 15 layers", "Deviation"


class ShareRefusingServer(viser.ViserServer):
    """viser without share links: a public tunnel would bypass the viewer links entirely.

    The button is hidden by the theme; a client that sends the request anyway is refused here.
    """

    def request_share_url(self, verbose: bool = True) -> str | None:
        log.warning(
            "refused a share-link request: TubeWatch views are reachable by viewer link only"
        )
        return None

    def disconnect_share_url(self) -> None:
        return None


def _request_path(server: viser.ViserServer, client_id: int) -> str | None:
    """The path the client's websocket asked for (which carries its ticket), or None.

    viser 1.1.1 (pinned) keeps each live websocket in ``_websock_server._live_connections``;
    it has no public accessor for the request. Anything unexpected here refuses the client.
    """
    try:
        connection = server._websock_server._live_connections[client_id]  # noqa: SLF001
        request = connection.request
        return None if request is None else str(request.path)
    except (AttributeError, KeyError):
        return None


def _size_cm(a: dict[str, Any]) -> str:
    size = (np.asarray(a["bbox_max"]) - np.asarray(a["bbox_min"])) * 100
    return " x ".join(f"{v:.0f}" for v in size)


def anomaly_label(a: dict[str, Any]) -> str:
    """One line of the side panel's anomaly list: kind, chainage, size, deviation."""
    return (
        f"#{a['index']} {a['kind']} | {a['chainage_m']:.2f} m | {_size_cm(a)} cm | "
        f"{1000 * a['max_deviation_m']:.0f} mm"
    )


class ClientView:
    """One browser's scene and side panel, built from one :class:`ViewerData`."""

    def __init__(self, client: viser.ClientHandle, data: ViewerData, max_overview: int) -> None:
        self.client, self.session = client, data.session
        a = data.artefact
        ref = Cloud(a.reference_points, a.reference_deviation_m, a.reference_labels)
        cmp = Cloud(a.comparison_points, a.comparison_deviation_m, a.comparison_labels)
        self.anomalies = list(self.session["anomalies"])
        self.boxes_min = np.array([x["bbox_min"] for x in self.anomalies]).reshape(-1, 3)
        self.boxes_max = np.array([x["bbox_max"] for x in self.anomalies]).reshape(-1, 3)
        ref = ref.take(
            level_of_detail(ref, self.boxes_min, self.boxes_max, max_overview // 2, seed=1)
        )
        cmp = cmp.take(
            level_of_detail(cmp, self.boxes_min, self.boxes_max, max_overview // 2, seed=2)
        )
        # Anomaly points are drawn once, in red, over both clouds.
        self.layers = {
            "reference": ref.take(ref.labels < 0),
            "comparison": cmp.take(cmp.labels < 0),
            "anomalies": Cloud(
                np.concatenate([ref.points[ref.labels >= 0], cmp.points[cmp.labels >= 0]]),
                np.concatenate(
                    [ref.deviation_m[ref.labels >= 0], cmp.deviation_m[cmp.labels >= 0]]
                ),
                np.concatenate([ref.labels[ref.labels >= 0], cmp.labels[cmp.labels >= 0]]),
            ),
        }
        self.layer_colours = {"reference": BLUE, "comparison": GREEN, "anomalies": RED}
        both = np.concatenate([ref.points, cmp.points, np.zeros((0, 3), np.float32)])
        if len(both) == 0:
            both = np.zeros((1, 3), np.float32)
        self.lo, self.hi = both.min(axis=0), both.max(axis=0)
        self.total_points = len(a.reference_points) + len(a.comparison_points)
        self.handles: dict[str, Any] = {}
        self.labels: list[Any] = []

    # --- scene ------------------------------------------------------------------------

    def build(self) -> None:
        scene, gui = self.client.scene, self.client.gui
        c, seg = self.session["comparison"], self.session["segment"]
        gui.add_markdown(
            f"**{self.session['tube_name']} / {seg['name']}**  \n"
            f"comparison {c['id']}, threshold {1000 * c['threshold_m']:.0f} mm"
        )
        self.client.camera.up_direction = (0.0, 0.0, 1.0)
        self.fly(*camera_for_overview(self.lo, self.hi))
        for name, cloud in self.layers.items():
            self.handles[name] = scene.add_point_cloud(
                f"/{name}",
                points=cloud.points,
                colors=self.layer_colours[name],
                point_size=ANOMALY_POINT_SIZE_M if name == "anomalies" else POINT_SIZE_M,
                point_shading="flat",
                precision="float32",
            )
        if self.anomalies:
            segments = np.concatenate(
                [box_edges(lo, hi) for lo, hi in zip(self.boxes_min, self.boxes_max, strict=True)]
            )
            self.handles["boxes"] = scene.add_line_segments(
                "/boxes", segments, BOX, thickness=3.0, thickness_units="screen"
            )
        self._add_chainage_labels()
        envelope = self.session.get("envelope")
        if envelope:
            outline = envelope_outline(
                tuple(envelope.get("centre_yz_m", (0.0, 0.0))),
                float(envelope.get("radius_m", 1.0)),
                (float(self.lo[0]), float(self.hi[0])),
            )
            self.handles["envelope"] = scene.add_line_segments(
                "/envelope", outline, ENVELOPE, thickness=2.0, thickness_units="screen"
            )
        self._add_panel()

    def _add_chainage_labels(self) -> None:
        ticks = chainage_ticks(
            (float(self.lo[0]), float(self.hi[0])), float(self.session["chainage_offset_m"])
        )
        y, z = float(self.lo[1]), float(self.lo[2])
        self.labels = [
            self.client.scene.add_label(
                f"/chainage/{chainage:.3f}", f"{chainage:.1f} m", position=(x, y, z)
            )
            for x, chainage in ticks
        ]

    # --- side panel -------------------------------------------------------------------

    def _add_panel(self) -> None:
        gui = self.client.gui
        with gui.add_folder("Layers"):
            for name in ("reference", "comparison", "anomalies", "boxes", "labels", "envelope"):
                if name not in self.handles and not (name == "labels" and self.labels):
                    continue
                count = len(self.layers[name].points) if name in self.layers else None
                label = name if count is None else f"{name} ({count:,} points)"
                box = gui.add_checkbox(label, initial_value=True)
                box.on_update(self._visibility_toggle(name))
        with gui.add_folder("Colouring"):
            threshold_mm = float(np.clip(1000 * self.session["comparison"]["threshold_m"], 1, 100))
            self.mode = gui.add_dropdown(
                "colour by", (LAYERS_MODE, DEVIATION_MODE), initial_value=LAYERS_MODE
            )
            self.threshold = gui.add_slider(
                "threshold [mm]", min=1.0, max=100.0, step=1.0, initial_value=threshold_mm
            )
            self.colour_bar = gui.add_html(colour_bar_html(threshold_mm / 1000), visible=False)
            self.mode.on_update(lambda _: self.recolour())
            self.threshold.on_update(lambda _: self.recolour())
        with gui.add_folder(f"Anomalies ({len(self.anomalies)})"):
            if not self.anomalies:
                gui.add_markdown("none")
            for i, a in enumerate(self.anomalies):
                button = gui.add_button(anomaly_label(a))
                button.on_click(self._flight_to(i))
            overview = gui.add_button("whole segment, from inside")
            overview.on_click(lambda _: self.fly(*camera_for_overview(self.lo, self.hi)))
            above = gui.add_button("whole segment, from above")
            above.on_click(lambda _: self.fly(*camera_from_above(self.lo, self.hi)))
        drawn = sum(len(c.points) for c in self.layers.values())
        gui.add_markdown(
            f"{drawn:,} of {self.total_points:,} points drawn (full resolution around anomalies); "
            "segment-local coordinates, float32."
        )

    def _visibility_toggle(self, name: str) -> Callable[[Any], None]:
        """The checkbox callback that shows or hides the layer ``name``."""
        return lambda event: self._set_visible(name, bool(event.target.value))

    def _flight_to(self, i: int) -> Callable[[Any], None]:
        """The button callback that flies to anomaly ``i``."""
        return lambda _: self.fly_to(i)

    def _set_visible(self, name: str, visible: bool) -> None:
        for handle in self.labels if name == "labels" else [self.handles[name]]:
            handle.visible = visible

    def recolour(self) -> None:
        """Apply the colouring mode and threshold to every cloud, at once."""
        threshold_m = float(self.threshold.value) / 1000.0
        deviation = self.mode.value == DEVIATION_MODE
        self.colour_bar.content = colour_bar_html(threshold_m)
        self.colour_bar.visible = deviation
        with self.client.atomic():
            for name, cloud in self.layers.items():
                if deviation:
                    self.handles[name].colors = deviation_colours(cloud.deviation_m, threshold_m)
                else:
                    self.handles[name].colors = np.tile(
                        np.asarray(self.layer_colours[name], np.uint8), (len(cloud.points), 1)
                    )

    def fly_to(self, i: int) -> None:
        axis_yz = (0.5 * float(self.lo[1] + self.hi[1]), 0.5 * float(self.lo[2] + self.hi[2]))
        self.fly(*camera_for_box(self.boxes_min[i], self.boxes_max[i], axis_yz))

    def fly(self, position: np.ndarray, look_at: np.ndarray) -> None:
        # Position first, then look_at: viser moves look_at along with the position.
        self.client.camera.position = position
        self.client.camera.look_at = look_at


class ViewerApp:
    """The viser server (127.0.0.1, ephemeral port) and the per-client scenes it builds."""

    def __init__(self, api: ViewerApi, max_overview: int = DEFAULT_OVERVIEW_POINTS) -> None:
        self.api, self.max_overview = api, max_overview
        self.server = ShareRefusingServer(host="127.0.0.1", port=0, verbose=False)
        self.server.gui.configure_theme(show_share_button=False, show_logo=False)
        self.server.gui.set_panel_label("TubeWatch")
        self.server.on_client_connect(self._on_connect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        path = _request_path(self.server, client.client_id)
        ticket = ticket_of(path) if path else None
        start = time.perf_counter()
        try:
            if ticket is None:
                raise TicketRefusedError("no viewer link")
            data = self.api.load(ticket)
        except TicketRefusedError as exc:
            log.warning("client %s refused: %s", client.client_id, exc)
            client.gui.add_markdown(f"**Refused:** {exc}. Open the 3D view from the dashboard.")
            return
        loaded = time.perf_counter()
        view = ClientView(client, data, self.max_overview)
        view.build()
        log.info(
            "client %s: comparison %s, loaded in %.2f s, scene of %d points sent in %.2f s",
            client.client_id,
            data.session["comparison"]["id"],
            loaded - start,
            sum(len(c.points) for c in view.layers.values()),
            time.perf_counter() - loaded,
        )

    def stop(self) -> None:
        self.server.stop()


def _async_check(api_url: str) -> Any:
    http = httpx.AsyncClient(base_url=api_url.rstrip("/"), timeout=30.0)

    async def check(ticket: str) -> bool:
        r = await http.get("/api/v1/viewer/session", headers={TICKET_HEADER: ticket})
        if r.status_code >= 500:
            r.raise_for_status()
        return r.status_code == 200

    return check


async def _serve(app: ViewerApp, api_url: str, host: str, port: int, dashboard_origin: str) -> None:
    gate = Gate(_async_check(api_url), app.port, host, port, dashboard_origin)
    await gate.start()
    print(
        f"TubeWatch viewer on http://{host}:{gate.port}/view/<ticket> (links come from the "
        f"dashboard), reading {api_url}; viser behind it on 127.0.0.1:{app.port}",
        flush=True,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await gate.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tubewatch viewer",
        description="The 3D viewer of comparisons (viser), behind viewer links from the API.",
    )
    parser.add_argument(
        "--api",
        default=os.environ.get("TUBEWATCH_API_URL", "http://127.0.0.1:8000"),
        help="base URL of the TubeWatch API (default TUBEWATCH_API_URL or http://127.0.0.1:8000)",
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument(
        "--dashboard-origin",
        default=os.environ.get("TUBEWATCH_PUBLIC_URL"),
        help="the origin whose dashboard may frame the viewer (default: TUBEWATCH_PUBLIC_URL, "
        "else the --api URL's)",
    )
    parser.add_argument(
        "--overview-points",
        type=int,
        default=DEFAULT_OVERVIEW_POINTS,
        help="points of the thinned overview, both clouds together",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    api = ViewerApi(args.api)
    app = ViewerApp(api, args.overview_points)
    try:
        origin = origin_of(args.dashboard_origin or args.api)
        asyncio.run(_serve(app, args.api, args.host, args.port, origin))
    finally:
        app.stop()
        api.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
