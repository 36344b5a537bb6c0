"""Reports of one comparison for people: the anomaly table as CSV, a PDF with pictures, and the
deviation profile along chainage that the dashboard and the PDF plot.

Everything here reads what the worker stored (the rows, the viewer NPZ, the tube JSON) and
summarises it; nothing is measured again. Lengths in metres unless a name says mm.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.db import get_or_404
from backend.core.errors import ServiceError
from backend.models import Artefact, Comparison, Scan, Segment, Tube
from backend.schemas import AnomalyPublic, ComparisonPublic, DeviationProfilePublic, SegmentPublic
from backend.services.chainage import file_to_tube_m
from backend.services.comparisons import (
    anomalies_of,
    artefact_of,
    comparison_public,
    stored_copy,
)
from backend.services.tubes import segment_public
from tubewatch.io.decision import DecisionArtefact
from tubewatch.io.viewer import ViewerArtefact

CSV_COLUMNS = (
    "anomaly_id",
    "index",
    "kind",
    "severity",
    "chainage_m",
    "centroid_x_m",
    "centroid_y_m",
    "centroid_z_m",
    "size_x_m",
    "size_y_m",
    "size_z_m",
    "max_deviation_mm",
    "mean_deviation_mm",
    "n_points",
    "in_envelope",
    "review_status",
    "reviewed_by",
    "reviewed_at",
    "review_note",
)


def comparison_file_to_tube_m(session: Session, comparison: Comparison) -> float:
    """The shift from the comparison's files' x to tube chainage (see ``chainage``)."""
    segment = get_or_404(session, Segment, comparison.segment_id)
    reference = get_or_404(session, Scan, comparison.reference_scan_id)
    return file_to_tube_m(
        segment.chainage_start_m,
        segment.chainage_end_m,
        (reference.bbox_min[0], reference.bbox_max[0]),
    )


def _binned(
    x: np.ndarray, dev: np.ndarray, lo: float, bin_m: float, n_bins: int, q: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Max and ``q``-quantile of |dev| (mm) per bin; NaN where a bin holds no supported point."""
    ok = np.isfinite(dev) & np.isfinite(x)
    idx = np.clip(((x[ok] - lo) / bin_m).astype(np.int64), 0, n_bins - 1)
    a = np.abs(dev[ok]).astype(np.float64) * 1000.0
    # One sort by (bin, |dev|) gives every bin's order statistics.
    order = np.lexsort((a, idx))
    a, idx = a[order], idx[order]
    count = np.bincount(idx, minlength=n_bins)
    end = np.cumsum(count)
    start = end - count
    peak = np.full(n_bins, np.nan)
    quant = np.full(n_bins, np.nan)
    full = count > 0
    peak[full] = a[end[full] - 1]
    quant[full] = a[start[full] + np.floor(q * (count[full] - 1)).astype(np.int64)]
    return peak, quant


def _listed(a: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), 3) for v in a]


def _bin_index(x: np.ndarray, lo: float, bin_m: float, n_bins: int) -> np.ndarray:
    index: np.ndarray = np.clip(((x - lo) / bin_m).astype(np.int64), 0, n_bins - 1)
    return index


def _masked_max(x: np.ndarray, values: np.ndarray, keep: np.ndarray, lo: float, bin_m: float,
                n_bins: int) -> np.ndarray:  # fmt: skip
    """Max of |values| (mm) per bin over the points ``keep`` selects; NaN where none."""
    ok = keep & np.isfinite(values) & np.isfinite(x)
    out = np.full(n_bins, -np.inf)
    np.maximum.at(out, _bin_index(x[ok], lo, bin_m, n_bins), np.abs(values[ok]) * 1000.0)
    out[~np.isfinite(out)] = np.nan
    return out


def _decision_profile(
    viewer: ViewerArtefact, decision: DecisionArtefact, lo: float, bin_m: float, n_bins: int
) -> dict[str, Any]:
    """The decision's measures per bin (see DeviationProfilePublic)."""
    cmp_x, ref_x = viewer.comparison_points[:, 0], viewer.reference_points[:, 0]
    if len(decision.comparison_changed) != len(cmp_x) or len(decision.reference_changed) != len(
        ref_x
    ):
        raise ValueError("the decision artefact does not match the viewer artefact's points")
    cmp_changed_max = _masked_max(
        cmp_x, viewer.comparison_deviation_m, decision.comparison_changed, lo, bin_m, n_bins
    )
    ref_changed_max = _masked_max(
        ref_x, viewer.reference_deviation_m, decision.reference_changed, lo, bin_m, n_bins
    )
    xs = np.concatenate([cmp_x, ref_x])
    supported = np.isfinite(
        np.concatenate([viewer.comparison_deviation_m, viewer.reference_deviation_m])
    )
    lod = np.concatenate([decision.comparison_lod_m, decision.reference_lod_m])
    ok = supported & np.isfinite(lod) & np.isfinite(xs)
    _, lod_p50 = _binned(xs[ok], lod[ok], lo, bin_m, n_bins, q=0.5)
    _, lod_p95 = _binned(xs[ok], lod[ok], lo, bin_m, n_bins, q=0.95)
    changed = np.concatenate([decision.comparison_changed, decision.reference_changed])
    in_anomaly = np.concatenate([viewer.comparison_labels, viewer.reference_labels]) >= 0
    finite_x = np.isfinite(xs)
    idx = _bin_index(xs[finite_x], lo, bin_m, n_bins)
    per_m = 1.0 / bin_m
    anomalous = np.bincount(idx[in_anomaly[finite_x]], minlength=n_bins) * per_m
    other = np.bincount(idx[(changed & ~in_anomaly)[finite_x]], minlength=n_bins) * per_m
    return {
        "decision": True,
        "comparison_changed_max_mm": _listed(cmp_changed_max),
        "reference_changed_max_mm": _listed(ref_changed_max),
        "lod_median_mm": _listed(lod_p50),
        "lod_p95_mm": _listed(lod_p95),
        "anomaly_points_per_m": [round(float(v), 2) for v in anomalous],
        "other_changed_per_m": [round(float(v), 2) for v in other],
    }


PROFILE_CACHE_SIZE = 8
"""Profiles kept in memory, by the content hashes of their artefacts and the request."""
_profiles: OrderedDict[tuple[Any, ...], DeviationProfilePublic] = OrderedDict()
_profiles_lock = threading.Lock()


def _profile_key(
    sha256: str,
    comparison_id: int,
    file_to_tube: float,
    bin_m: float,
    threshold_m: float,
    decision_sha256: str | None,
) -> tuple[Any, ...]:
    # Content hashes, not paths: a file read from S3 is a fresh download each time.
    return (sha256, comparison_id, file_to_tube, bin_m, threshold_m, decision_sha256)


def _cached(key: tuple[Any, ...]) -> DeviationProfilePublic | None:
    with _profiles_lock:
        found = _profiles.get(key)
        if found is not None:
            _profiles.move_to_end(key)
        return found


def _profile_of(
    viewer_npz: Path,
    comparison_id: int,
    file_to_tube: float,
    bin_m: float,
    threshold_mm: float,
    decision_npz: Path | None,
) -> DeviationProfilePublic:
    viewer = ViewerArtefact.read(viewer_npz)
    offset_m = float(viewer.origin[0]) + file_to_tube
    cmp_x, cmp_dev = viewer.comparison_points[:, 0], viewer.comparison_deviation_m
    ref_x, ref_dev = viewer.reference_points[:, 0], viewer.reference_deviation_m
    xs = np.concatenate([cmp_x, ref_x])
    if len(xs) == 0:
        return DeviationProfilePublic(
            comparison_id=comparison_id, bin_m=bin_m, threshold_mm=threshold_mm, chainage_m=[],
            comparison_max_mm=[], comparison_p95_mm=[], reference_max_mm=[],
            reference_p95_mm=[], points=0,
        )  # fmt: skip
    lo, hi = float(np.nanmin(xs)), float(np.nanmax(xs))
    n_bins = max(1, int(np.ceil((hi - lo) / bin_m)) or 1)
    cmp_max, cmp_p95 = _binned(cmp_x, cmp_dev, lo, bin_m, n_bins)
    ref_max, ref_p95 = _binned(ref_x, ref_dev, lo, bin_m, n_bins)
    centres = offset_m + lo + (np.arange(n_bins) + 0.5) * bin_m
    measures: dict[str, Any] = {}
    if decision_npz is not None:
        measures = _decision_profile(viewer, DecisionArtefact.read(decision_npz), lo, bin_m, n_bins)
    return DeviationProfilePublic(
        comparison_id=comparison_id,
        bin_m=bin_m,
        threshold_mm=threshold_mm,
        chainage_m=[round(float(c), 4) for c in centres],
        comparison_max_mm=_listed(cmp_max),
        comparison_p95_mm=_listed(cmp_p95),
        reference_max_mm=_listed(ref_max),
        reference_p95_mm=_listed(ref_p95),
        points=int(len(xs)),
        **measures,
    )


def deviation_profile(
    viewer_npz: Path,
    sha256: str,
    file_to_tube: float,
    threshold_m: float,
    bin_m: float = 0.25,
    *,
    comparison_id: int,
    decision_npz: Path | None = None,
    decision_sha256: str | None = None,
) -> DeviationProfilePublic:
    """The deviation profile of a comparison from its viewer NPZ and, when it has one, its
    decision NPZ (cached by content hash: the store is content-addressed)."""
    if not bin_m > 0:
        raise ValueError(f"bin_m must be positive, got {bin_m}")
    if decision_npz is not None and decision_sha256 is None:
        decision_sha256 = f"unhashed:{decision_npz}"
    key = _profile_key(sha256, comparison_id, file_to_tube, bin_m, threshold_m, decision_sha256)
    found = _cached(key)
    if found is None:
        found = _profile_of(
            viewer_npz, comparison_id, file_to_tube, bin_m, threshold_m * 1000.0, decision_npz
        )
        with _profiles_lock:
            _profiles[key] = found
            while len(_profiles) > PROFILE_CACHE_SIZE:
                _profiles.popitem(last=False)
    return found


def comparison_profile(
    ctx: ServiceContext, session: Session, comparison: Comparison, bin_m: float
) -> DeviationProfilePublic:
    """A finished comparison's deviation profile in tube chainage (409 before it is done)."""
    artefact = artefact_of(session, comparison, "viewer")
    decision: Artefact | None = None
    # Stored before the decision was kept: the profile says so (decision False).
    with contextlib.suppress(ServiceError):
        decision = artefact_of(session, comparison, "decision")
    shift = comparison_file_to_tube_m(session, comparison)
    decision_sha = decision.sha256 if decision is not None else None
    key = _profile_key(
        artefact.sha256, comparison.id, shift, bin_m, comparison.threshold_m, decision_sha
    )
    if (found := _cached(key)) is not None:
        return found  # no download from the store
    what = f"the viewer artefact of comparison {comparison.id}"
    with contextlib.ExitStack() as files:
        path = files.enter_context(stored_copy(ctx, artefact.path, what))
        decision_path = (
            files.enter_context(stored_copy(ctx, decision.path, "the decision artefact"))
            if decision is not None
            else None
        )
        return deviation_profile(
            path,
            artefact.sha256,
            shift,
            comparison.threshold_m,
            bin_m,
            comparison_id=comparison.id,
            decision_npz=decision_path,
            decision_sha256=decision_sha,
        )


def tube_profile(
    ctx: ServiceContext, session: Session, comparison: Comparison, *, required: bool = False
) -> dict[str, Any] | None:
    """The comparison's tube artefact, its chainages shifted to the tube's (None if it has none
    and ``required`` is False)."""
    try:
        artefact = artefact_of(session, comparison, "tube")
    except ServiceError:
        if required:
            raise
        return None
    with stored_copy(ctx, artefact.path, "the tube artefact") as path:
        data: dict[str, Any] = json.loads(path.read_text())
    shift = comparison_file_to_tube_m(session, comparison)
    data["chainage_m"] = [None if v is None else v + shift for v in data.get("chainage_m", [])]
    return data


def report_context(ctx: ServiceContext, session: Session, comparison: Comparison) -> ReportContext:
    """What the PDF of a comparison shows (profiles only once it is done)."""
    segment = get_or_404(session, Segment, comparison.segment_id)
    profile, tube = None, None
    if comparison.status == "done":
        profile = comparison_profile(ctx, session, comparison, 0.25)
        tube = tube_profile(ctx, session, comparison)
    return ReportContext(
        tube_name=get_or_404(session, Tube, segment.tube_id).name,
        segment=segment_public(session, segment),
        comparison=comparison_public(session, comparison),
        anomalies=anomalies_of(session, comparison.id),
        profile=profile,
        tube_profile=tube,
    )


# --- CSV --------------------------------------------------------------------------------


def _csv_safe(text: str) -> str:
    """Text a spreadsheet will not run as a formula (CSV injection)."""
    return "'" + text if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text


def anomalies_csv(anomalies: list[AnomalyPublic]) -> str:
    """One row per anomaly (columns ``CSV_COLUMNS``), metres and millimetres as named."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for a in anomalies:
        size = np.asarray(a.bbox_max) - np.asarray(a.bbox_min)
        writer.writerow(
            [
                a.id,
                a.index,
                a.kind,
                a.severity,
                f"{a.chainage_m:.4f}",
                *(f"{v:.4f}" for v in a.centroid),
                *(f"{v:.4f}" for v in size),
                f"{1000 * a.max_deviation_m:.1f}",
                f"{1000 * a.mean_deviation_m:.1f}",
                a.n_points,
                "yes" if a.in_envelope else "no",
                a.review_status,
                _csv_safe(a.reviewed_by or ""),
                a.reviewed_at.isoformat() if a.reviewed_at else "",
                _csv_safe(a.review_note),
            ]
        )
    return out.getvalue()


# --- PDF --------------------------------------------------------------------------------


@dataclass
class ReportContext:
    """What a PDF report shows; ``tube_profile`` is the comparison's tube JSON (or None)."""

    tube_name: str
    segment: SegmentPublic
    comparison: ComparisonPublic
    anomalies: list[AnomalyPublic]
    profile: DeviationProfilePublic | None = None
    tube_profile: dict[str, Any] | None = None
    """The tube artefact's JSON, chainages already in the tube's."""
    generated_at: datetime = field(default_factory=lambda: datetime.now(UTC))


def _fmt_mm(value_m: Any) -> str:
    return "-" if value_m is None else f"{1000 * float(value_m):.1f} mm"


def _plot(
    title: str,
    x: list[float],
    series: list[tuple[str, list[float | None], Any]],
    y_label: str,
    hline: float | None = None,
    width: float = 480,
    height: float = 150,
    markers: list[tuple[float, str]] | None = None,
    hline_label: str = "threshold",
) -> Any:
    """A small line chart (reportlab Drawing) with a legend of its series; None values break a
    line; ``markers`` draw a dashed vertical line with a label at each chainage."""
    from reportlab.graphics.charts.lineplots import LinePlot
    from reportlab.graphics.shapes import Drawing, Line, String
    from reportlab.lib import colors

    legend_h = 12
    drawing = Drawing(width, height + 30 + legend_h)
    drawing.add(String(0, height + 16 + legend_h, title, fontName="Helvetica-Bold", fontSize=9))
    plot = LinePlot()
    plot.x, plot.y, plot.width, plot.height = 40, 20, width - 60, height - 20
    data, styles = [], []
    legend: list[tuple[str, Any]] = []
    for name, ys, colour in series:
        pts = [(xv, yv) for xv, yv in zip(x, ys, strict=True) if yv is not None and xv == xv]
        if pts:
            data.append(pts)
            styles.append(colour)
            legend.append((name, colour))
    if hline is not None:
        legend.append((hline_label, colors.red))
    lx = 0.0
    for name, colour in legend:
        y = height + 8
        drawing.add(Line(lx, y + 3, lx + 14, y + 3, strokeColor=colour, strokeWidth=1.5))
        drawing.add(String(lx + 17, y, name, fontName="Helvetica", fontSize=6.5))
        lx += 24 + 3.3 * len(name)
    if not data:
        drawing.add(String(40, height / 2, "no data", fontName="Helvetica", fontSize=9))
        return drawing
    plot.data = data
    for i, colour in enumerate(styles):
        plot.lines[i].strokeColor = colour
        plot.lines[i].strokeWidth = 0.8
    plot.xValueAxis.labelTextFormat = "%.1f"
    plot.yValueAxis.labelTextFormat = "%.1f"
    plot.xValueAxis.labels.fontSize = plot.yValueAxis.labels.fontSize = 7
    ys_all = [p[1] for d in data for p in d] + ([hline] if hline is not None else [])
    plot.yValueAxis.valueMin = min(0.0, min(ys_all))
    plot.yValueAxis.valueMax = max(ys_all) * 1.1 if max(ys_all) > 0 else 1.0
    xs_all = [p[0] for d in data for p in d]
    plot.xValueAxis.valueMin, plot.xValueAxis.valueMax = min(xs_all), max(xs_all)
    drawing.add(plot)
    span = plot.yValueAxis.valueMax - plot.yValueAxis.valueMin
    if hline is not None:
        y = plot.y + plot.height * (hline - plot.yValueAxis.valueMin) / span
        drawing.add(
            Line(plot.x, y, plot.x + plot.width, y, strokeColor=colors.red, strokeDashArray=[3, 2])
        )
    x0, x1 = plot.xValueAxis.valueMin, plot.xValueAxis.valueMax
    for at, label in markers or []:
        if x1 > x0 and x0 <= at <= x1:
            mx = plot.x + plot.width * (at - x0) / (x1 - x0)
            drawing.add(
                Line(
                    mx,
                    plot.y,
                    mx,
                    plot.y + plot.height,
                    strokeColor=colors.HexColor("#ff1a1a"),
                    strokeDashArray=[1, 2],
                    strokeWidth=0.6,
                )  # fmt: skip
            )
            drawing.add(String(mx + 1, plot.y + plot.height - 6, label, fontSize=6,
                               fillColor=colors.HexColor("#ff1a1a")))  # fmt: skip
    drawing.add(String(0, 4, y_label, fontName="Helvetica", fontSize=7))
    drawing.add(String(width - 90, 4, "chainage [m]", fontName="Helvetica", fontSize=7))
    return drawing


def decision_plots(report: ReportContext) -> list[Any]:
    """The pictures of the verdict: the deviation of what changed beyond the tolerance (the
    level of detection, or the threshold where that is larger), and changed points per metre,
    with the anomalies marked, so the pictures and the anomaly table tell the same story."""
    from reportlab.lib import colors

    p = report.profile
    if p is None or not p.chainage_m:
        return []
    markers = [(a.chainage_m, f"#{a.index}") for a in report.anomalies]
    if not p.decision:
        return [
            _plot(
                f"|deviation| of all points per {p.bin_m:g} m (this comparison was stored before "
                "the decision's measures were kept: run it again to see them)",
                p.chainage_m,
                [
                    ("comparison, max", p.comparison_max_mm, colors.HexColor("#19b34a")),
                    ("reference, max", p.reference_max_mm, colors.HexColor("#1f4fff")),
                ],
                "|deviation| [mm]",
                hline=p.threshold_mm,
                markers=markers,
            )
        ]
    return [
        _plot(
            f"What the decision rests on: |deviation| of changed points, per {p.bin_m:g} m",
            p.chainage_m,
            [
                ("appeared / moved in", p.comparison_changed_max_mm, colors.HexColor("#19b34a")),
                ("missing / moved out", p.reference_changed_max_mm, colors.HexColor("#1f4fff")),
                ("tolerance, 95th pct.", p.lod_p95_mm, colors.HexColor("#888888")),
                ("tolerance, median", p.lod_median_mm, colors.HexColor("#bbbbbb")),
            ],
            "|deviation| [mm]",
            hline=p.threshold_mm,
            markers=markers,
        ),
        _plot(
            "Changed points per metre",
            p.chainage_m,
            [
                ("in an anomaly", list(p.anomaly_points_per_m), colors.HexColor("#ff1a1a")),
                ("changed, in no anomaly", list(p.other_changed_per_m), colors.HexColor("#444444")),
            ],
            "points per metre",
            markers=markers,
        ),
    ]


def tube_plots(tube: dict[str, Any] | None) -> list[Any]:
    """The tube's profiles: diameter for a round section, width and height for a box, and the
    gradient for both."""
    from reportlab.lib import colors

    tp = tube or {}
    if not tp.get("chainage_m"):
        return []
    chain = [v if v is not None else float("nan") for v in tp["chainage_m"]]

    def mm(key: str) -> list[float | None]:
        return [None if v is None else 1000 * v for v in tp.get(key) or [None] * len(chain)]

    section = tp.get("section", "circular")
    out = []
    if section == "rectangular":
        out.append(
            _plot(
                "tube cross-section (rectangular): width and height",
                chain,
                [("width", mm("width_m"), colors.black), ("height", mm("height_m"), colors.grey)],
                "size [mm]",
            )
        )
    elif section == "circular":
        out.append(
            _plot(
                "tube diameter (circular section)",
                chain,
                [("diameter", mm("diameter_m"), colors.black)],
                "diameter [mm]",
            )  # fmt: skip
        )
    out.append(
        _plot(
            "gradient of the centreline",
            chain,
            [("gradient", tp.get("gradient_percent", []), colors.black)],
            "gradient [%]",
        )
    )
    return out


def comparison_pdf(report: ReportContext) -> bytes:
    """A PDF of one comparison: what was compared, registration quality, the anomaly table,
    deviation along chainage and the tube's diameter and gradient profiles."""
    from xml.sax.saxutils import escape

    from reportlab.lib import colors
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.styles import getSampleStyleSheet
    from reportlab.lib.units import mm
    from reportlab.platypus import Paragraph, SimpleDocTemplate, Spacer, Table, TableStyle

    c, seg = report.comparison, report.segment
    styles = getSampleStyleSheet()
    small = styles["BodyText"].clone("small", fontSize=8, leading=10)
    out = io.BytesIO()
    doc = SimpleDocTemplate(
        out,
        pagesize=A4,
        leftMargin=15 * mm,
        rightMargin=15 * mm,
        topMargin=15 * mm,
        bottomMargin=15 * mm,
        title=f"TubeWatch comparison {c.id}",
        author="TubeWatch",
    )
    grid = TableStyle(
        [
            ("FONT", (0, 0), (-1, -1), "Helvetica", 8),
            ("FONT", (0, 0), (-1, 0), "Helvetica-Bold", 8),
            ("GRID", (0, 0), (-1, -1), 0.25, colors.grey),
            ("VALIGN", (0, 0), (-1, -1), "TOP"),
        ]
    )
    story: list[Any] = [
        Paragraph(f"TubeWatch comparison {c.id}", styles["Title"]),
        Paragraph(
            escape(
                f"Tube {report.tube_name}, segment {seg.name} (chainage "
                f"{seg.chainage_start_m:.2f} to {seg.chainage_end_m:.2f} m). Generated "
                f"{report.generated_at:%Y-%m-%d %H:%M} UTC."
            ),
            small,
        ),
        Spacer(1, 4 * mm),
    ]
    reg = c.registration or {}
    facts = [
        ["status", c.status + (f" ({c.error})" if c.error else "")],
        ["reference scan / comparison scan", f"{c.reference_scan_id} / {c.scan_id}"],
        ["threshold", _fmt_mm(c.threshold_m)],
        ["finished", f"{c.finished_at:%Y-%m-%d %H:%M:%S} UTC" if c.finished_at else "-"],
        ["anomalies", str(len(report.anomalies))],
        ["registration", f"{reg.get('method', '-')}, converged: {reg.get('converged', '-')}"],
        ["registration RMSE", _fmt_mm(reg.get("rmse_m"))],
        ["alignment error", _fmt_mm(reg.get("alignment_error_m"))],
        ["ICP iterations / inliers", f"{reg.get('iterations', '-')} / {reg.get('n_inliers', '-')}"],
    ]
    table = Table(
        [[k, Paragraph(escape(str(v)), small)] for k, v in facts], colWidths=[55 * mm, 120 * mm]
    )
    table.setStyle(
        TableStyle(
            [
                ("FONT", (0, 0), (-1, -1), "Helvetica", 8),
                ("GRID", (0, 0), (-1, -1), 0.25, colors.grey),
                ("VALIGN", (0, 0), (-1, -1), "TOP"),
            ]
        )
    )
    story += [table, Spacer(1, 5 * mm), Paragraph("Anomalies", styles["Heading2"])]
    rows = [["#", "kind", "severity", "chainage [m]", "size [cm]", "max dev. [mm]", "review"]]
    for a in report.anomalies:
        size = (np.asarray(a.bbox_max) - np.asarray(a.bbox_min)) * 100
        rows.append(
            [
                str(a.index),
                a.kind,
                a.severity,
                f"{a.chainage_m:.3f}",
                " x ".join(f"{v:.0f}" for v in size),
                f"{1000 * a.max_deviation_m:.1f}",
                a.review_status.replace("_", " "),
            ]
        )
    if len(rows) == 1:
        rows.append(["", "none", "", "", "", "", ""])
    anomalies = Table(rows, repeatRows=1)
    anomalies.setStyle(grid)
    story += [anomalies, Spacer(1, 5 * mm)]
    story += decision_plots(report)
    story += tube_plots(report.tube_profile)
    doc.build(story)
    return out.getvalue()
