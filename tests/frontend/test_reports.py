"""Reports of a comparison: the CSV table, the deviation profile against a plain loop, the PDF."""

from __future__ import annotations

import csv
import io
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from backend.schemas import AnomalyPublic, ComparisonPublic, SegmentPublic
from backend.services.chainage import file_to_tube_m
from backend.services.reports import (
    CSV_COLUMNS,
    ReportContext,
    anomalies_csv,
    comparison_pdf,
    deviation_profile,
)
from tubewatch.io.viewer import ViewerArtefact

NOW = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)


def _anomaly(i: int, **kw: object) -> AnomalyPublic:
    data = dict(
        id=10 + i,
        comparison_id=1,
        segment_id=1,
        index=i,
        kind="appeared",
        centroid=[2.0 + i, 0.1, 0.2],
        bbox_min=[1.9 + i, 0.05, 0.0],
        bbox_max=[2.1 + i, 0.15, 0.3],
        chainage_m=1002.0 + i,
        local_chainage_m=2.0 + i,
        max_deviation_m=0.045,
        mean_deviation_m=0.03,
        n_points=120,
        n_points_comparison=120,
        n_points_reference=0,
        displacement_m=None,
        notes=[],
        severity="high",
        in_envelope=False,
        review_status="new",
        reviewed_by=None,
        reviewed_at=None,
        review_note="",
        created_at=NOW,
    )
    data.update(kw)
    return AnomalyPublic.model_validate(data)


def test_csv_has_one_row_per_anomaly_and_no_formulas() -> None:
    rows = [
        _anomaly(0),
        _anomaly(1, review_status="acknowledged", reviewed_by="op", review_note="=HYPERLINK(1)"),
    ]
    table = list(csv.DictReader(io.StringIO(anomalies_csv(rows))))
    assert list(table[0].keys()) == list(CSV_COLUMNS)
    assert [r["anomaly_id"] for r in table] == ["10", "11"]
    assert table[1]["review_status"] == "acknowledged" and table[1]["reviewed_by"] == "op"
    assert table[0]["chainage_m"] == "1002.0000" and table[0]["max_deviation_mm"] == "45.0"
    assert table[0]["size_x_m"] == "0.2000"
    assert table[1]["review_note"] == "'=HYPERLINK(1)", "a spreadsheet must not run it"


def _npz(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    n, m = 30_000, 25_000
    ref = (rng.random((n, 3)) * [10, 2, 3]).astype(np.float32)
    cmp = (rng.random((m, 3)) * [10, 2, 3]).astype(np.float32)
    ref_dev = rng.normal(0, 0.01, n).astype(np.float32)
    cmp_dev = rng.normal(0, 0.01, m).astype(np.float32)
    ref_dev[::7] = np.nan
    ViewerArtefact(
        reference_points=ref,
        comparison_points=cmp,
        reference_deviation_m=ref_dev,
        comparison_deviation_m=cmp_dev,
        reference_labels=np.full(n, -1),
        comparison_labels=np.full(m, -1),
        origin=np.array([500.0, 0.0, 0.0]),
        T_reference_comparison=np.eye(4),
        chainage_start_m=500.0,
    ).write(path)
    return path


def _plain(x: np.ndarray, dev: np.ndarray, edges: np.ndarray) -> tuple[list, list]:
    peaks, p95s = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        last = hi == edges[-1]
        sel = (x >= lo) & ((x <= hi) if last else (x < hi)) & np.isfinite(dev)
        a = np.sort(np.abs(dev[sel].astype(np.float64)) * 1000)
        peaks.append(a[-1] if len(a) else None)
        p95s.append(a[int(np.floor(0.95 * (len(a) - 1)))] if len(a) else None)
    return peaks, p95s


def test_deviation_profile_matches_a_plain_loop(tmp_path: Path) -> None:
    path = _npz(tmp_path / "viewer.npz")
    profile = deviation_profile(
        path, "sha-a", file_to_tube=0.0, threshold_m=0.02, bin_m=0.5, comparison_id=1
    )
    with np.load(path) as npz:
        cmp, ref = npz["comparison_points"], npz["reference_points"]
        cmp_dev, ref_dev = npz["comparison_deviation_m"], npz["reference_deviation_m"]
    lo = float(min(cmp[:, 0].min(), ref[:, 0].min()))
    n_bins = len(profile.chainage_m)
    edges = lo + 0.5 * np.arange(n_bins + 1)
    peaks, p95s = _plain(cmp[:, 0], cmp_dev, edges)
    ref_peaks, _ = _plain(ref[:, 0], ref_dev, edges)
    assert np.allclose(profile.comparison_max_mm, np.round(peaks, 3))
    assert np.allclose(profile.comparison_p95_mm, np.round(p95s, 3))
    assert np.allclose(profile.reference_max_mm, np.round(ref_peaks, 3))
    # Chainage: the NPZ origin's x (500 m) plus the local bin centres.
    assert abs(profile.chainage_m[0] - (500.0 + lo + 0.25)) < 1e-3
    assert profile.threshold_mm == 20.0 and profile.points == len(cmp) + len(ref)


def test_file_to_tube_follows_the_segment() -> None:
    assert file_to_tube_m(1000.0, 1015.0, (1000.2, 1014.9)) == 0.0, "files in tube chainage"
    assert file_to_tube_m(1000.0, 1015.0, (0.1, 14.9)) == 1000.0, "files segment-local"


def _segment() -> SegmentPublic:
    return SegmentPublic(
        id=1,
        tube_id=1,
        name="S01",
        chainage_start_m=500.0,
        chainage_end_m=510.0,
        reference_scan_id=1,
        created_at=NOW,
    )


def _comparison() -> ComparisonPublic:
    return ComparisonPublic(
        id=7,
        segment_id=1,
        reference_scan_id=1,
        scan_id=2,
        status="done",
        progress=1.0,
        stage="done",
        threshold_m=0.02,
        params={},
        registration={"rmse_m": 0.004, "converged": True, "method": "icp", "iterations": 12},
        timings_s={"total": 3.0},
        error=None,
        trigger="upload",
        attempts=1,
        created_at=NOW,
        started_at=NOW,
        finished_at=NOW,
    )


def test_pdf_report_is_a_pdf(tmp_path: Path) -> None:
    path = _npz(tmp_path / "viewer.npz", seed=1)
    report = ReportContext(
        tube_name="T1 <east>",
        segment=_segment(),
        comparison=_comparison(),
        anomalies=[_anomaly(0), _anomaly(1, kind="missing")],
        profile=deviation_profile(path, "sha-b", 0.0, 0.02, comparison_id=7),
        tube_profile={
            "chainage_m": [500.5, 501.5, None, 503.5],
            "diameter_m": [3.5, 3.501, None, 3.499],
            "gradient_percent": [0.1, 0.12, None, 0.09],
        },
    )
    pdf = comparison_pdf(report)
    assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")
    assert len(pdf) > 3000
    assert b"TubeWatch comparison 7" in pdf  # the document title, in the info dictionary


def test_the_profile_shows_what_the_decision_rests_on(tmp_path: Path) -> None:
    """Noise of 30 mm everywhere (above a 20 mm threshold, but inside a 40 mm level of
    detection) and one object that changed at x = 2 m: the decision's measures show only the
    object, where the all-points maximum shows 30 mm along the whole segment."""
    from backend.services.reports import decision_plots
    from tubewatch.io.decision import DecisionArtefact

    rng = np.random.default_rng(5)
    n = 40_000
    pts = (rng.random((n, 3)) * [10, 2, 3]).astype(np.float32)
    dev = np.full(n, 0.03, dtype=np.float32) * rng.choice([-1, 1], n).astype(np.float32)
    obj = (pts[:, 0] > 1.9) & (pts[:, 0] < 2.1) & (pts[:, 1] < 0.5)
    dev[obj] = 0.07
    labels = np.where(obj, 0, -1).astype(np.int32)
    viewer = tmp_path / "viewer.npz"
    ViewerArtefact(
        reference_points=pts, comparison_points=pts, reference_deviation_m=dev,
        comparison_deviation_m=dev, reference_labels=np.full(n, -1, np.int32),
        comparison_labels=labels, origin=np.zeros(3), T_reference_comparison=np.eye(4),
        chainage_start_m=0.0,
    ).write(viewer)  # fmt: skip
    stray = np.zeros(n, dtype=bool)
    stray[np.flatnonzero(pts[:, 0] > 8.0)[:5]] = True  # a few changed points in no anomaly
    decision = tmp_path / "decision.npz"
    DecisionArtefact(
        reference_changed=np.zeros(n, bool), comparison_changed=obj | stray,
        reference_lod_m=np.full(n, 0.04, np.float32), comparison_lod_m=np.full(n, 0.04, np.float32),
    ).write(decision)  # fmt: skip
    p = deviation_profile(
        viewer, "sha-v", 0.0, 0.02, 0.5, comparison_id=9, decision_npz=decision,
        decision_sha256="sha-d",
    )  # fmt: skip
    chain = np.asarray(p.chainage_m)
    assert p.decision
    assert min(v for v in p.comparison_max_mm if v is not None) > 29.0  # the misleading view
    changed = np.array([np.nan if v is None else v for v in p.comparison_changed_max_mm])
    at_object = np.abs(chain - 2.0) < 0.3
    assert np.nanmax(changed[at_object]) == 70.0
    assert np.all(np.isnan(changed[~at_object & (chain < 8.0)]))
    assert all(abs(v - 40.0) < 1e-3 for v in p.lod_median_mm if v is not None)
    per_m = np.asarray(p.anomaly_points_per_m)
    assert per_m[at_object].sum() == obj.sum() / 0.5 and per_m[~at_object].sum() == 0
    assert np.asarray(p.other_changed_per_m).sum() == 5 / 0.5
    assert all(v is None for v in p.reference_changed_max_mm)

    report = ReportContext(
        tube_name="T1", segment=_segment(), comparison=_comparison(),
        anomalies=[_anomaly(0, chainage_m=2.0)],
        profile=p,
    )  # fmt: skip
    plots = decision_plots(report)
    texts = [[getattr(c, "text", "") for c in d.contents if hasattr(c, "text")] for d in plots]
    assert texts[0][0].startswith("What the decision rests on")
    assert {"appeared / moved in", "tolerance, median", "threshold", "#0"} <= set(texts[0])
    assert {"in an anomaly", "changed, in no anomaly", "points per metre"} <= set(texts[1])
    assert comparison_pdf(report).startswith(b"%PDF-")
