"""Real-time segmenting against a plain all-at-once reference cut."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from tubewatch.scan.assemble import AssembleParams, StreamAssembler, assemble
from tubewatch.scan.segmenter import Segment, Segmenter
from tubewatch.scan.types import Odometry, PointCloud, ScanLine

BOUNDS = [(0.0, 10.0), (10.0, 20.0), (20.0, 30.0)]


def tube_points(x_from: float, x_to: float, n: int, seed: int = 0) -> NDArray[np.float64]:
    """(n, 3) absolute points on a 1.5 m tube wall, x ascending."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(x_from, x_to, n))
    a = rng.uniform(0, 2 * math.pi, n)
    return np.column_stack([x, 1.5 * np.cos(a), 1.5 * np.sin(a)])


def chunks_of(points: NDArray[np.float64], origin_x: float, cuts: NDArray[np.int64]) -> list:
    """Split absolute points into PointCloud chunks local to (origin_x, 0, 0)."""
    origin = np.array([origin_x, 0.0, 0.0])
    pieces = np.split(np.arange(len(points)), cuts)
    return [
        PointCloud(
            (points[idx] - origin).astype(np.float32), {"line": idx.astype(np.int32)}, origin
        )
        for idx in pieces
    ]


def reference_cut(
    points: NDArray[np.float64], index: int, bounds: list, overlap_m: float
) -> NDArray[np.int64]:
    """Indices of the points a segment must hold: x in [start - overlap, end + overlap)."""
    start, end = bounds[index]
    x = points[:, 0]
    return np.flatnonzero((x >= start - overlap_m) & (x < end + overlap_m))


def run_through(
    segmenter: Segmenter, chunks: list, *, lag_m: float = 0.0, direction: int = 1
) -> tuple[list[Segment], list[int]]:
    """Feed chunks with the mover at the chunk's far end; collect segments and open counts."""
    out: list[Segment] = []
    open_counts = []
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        x = chunk.absolute()[:, 0]
        mover = (x.max() if direction > 0 else x.min()) + direction * lag_m
        out += segmenter.add(chunk, float(mover))
        open_counts.append(len(segmenter.open_segment_indices))
    return out, open_counts


def check_against_reference(
    segment: Segment, points: NDArray[np.float64], bounds: list, overlap_m: float
) -> None:
    expected = reference_cut(points, segment.index, bounds, overlap_m)
    got = np.sort(segment.cloud.fields["line"])
    np.testing.assert_array_equal(got, expected)
    assert segment.cloud.origin.tolist() == [bounds[segment.index][0], 0.0, 0.0]
    order = np.argsort(segment.cloud.fields["line"])
    np.testing.assert_allclose(segment.cloud.absolute()[order], points[expected], atol=2e-6)


def test_segments_come_out_when_the_mover_passes_end_plus_overlap() -> None:
    points = tube_points(-1.0, 30.3, 30_000)  # the run ends inside the last overlap
    chunks = chunks_of(points, 0.0, np.arange(250, len(points), 250))
    seg = Segmenter(BOUNDS, overlap_m=0.5)
    emitted_at: dict[int, tuple[float, float]] = {}
    previous = -math.inf
    for chunk in chunks:
        mover = float(chunk.absolute()[:, 0].max())
        for s in seg.add(chunk, mover):
            emitted_at[s.index] = (previous, mover)
            assert not s.partial
            check_against_reference(s, points, BOUNDS, 0.5)
        previous = mover
    # Each came out with the first chunk that took the mover past end + 0.5 m, not before.
    assert sorted(emitted_at) == [0, 1]
    assert emitted_at[0][0] <= 10.5 < emitted_at[0][1]
    assert emitted_at[1][0] <= 20.5 < emitted_at[1][1]
    (last,) = seg.flush()
    assert last.index == 2 and last.partial  # the mover stopped at 30.3, short of 30 + 0.5
    check_against_reference(last, points, BOUNDS, 0.5)
    assert seg.flush() == [] and seg.open_segment_indices == []
    assert seg.late_point_count == 0
    outside = np.sum((points[:, 0] < -0.5) | (points[:, 0] >= 30.5))
    assert seg.unassigned_point_count == outside


def test_memory_holds_only_open_segments() -> None:
    bounds = [(10.0 * k, 10.0 * (k + 1)) for k in range(20)]
    points = tube_points(0.0, 200.0, 40_000, seed=3)
    chunks = chunks_of(points, 0.0, np.arange(100, len(points), 100))
    seg = Segmenter(bounds, overlap_m=0.5)
    segments, open_counts = run_through(seg, chunks)
    segments += seg.flush()
    assert [s.index for s in segments] == list(range(20))
    assert max(open_counts) <= 2  # the segment being scanned and the one in its overlap
    for s in segments:
        check_against_reference(s, points, bounds, 0.5)


def test_direction_minus_one_cuts_the_same_segments_in_travel_order() -> None:
    points = tube_points(-0.3, 31.0, 20_000, seed=1)[::-1].copy()  # the mover travels -x
    chunks = chunks_of(points, 30.0, np.arange(200, len(points), 200))
    seg = Segmenter(BOUNDS, overlap_m=0.5, direction=-1)
    segments, _ = run_through(seg, chunks, direction=-1)
    assert [s.index for s in segments] == [2, 1]
    assert not any(s.partial for s in segments)
    (first,) = seg.flush()
    assert first.index == 0 and first.partial
    for s in [*segments, first]:
        check_against_reference(s, points, BOUNDS, 0.5)


def test_a_run_beginning_inside_a_segment_marks_it_partial() -> None:
    points = tube_points(14.0, 30.3, 10_000)
    chunks = chunks_of(points, 14.0, np.arange(100, len(points), 100))
    seg = Segmenter(BOUNDS, overlap_m=0.5, start_chainage_m=14.0)
    segments, _ = run_through(seg, chunks)
    assert [(s.index, s.partial) for s in segments] == [(1, True)]
    # Without start_chainage_m the first mover chainage given stands for it.
    seg2 = Segmenter([(0.0, 10.0), (20.0, 30.0)], overlap_m=0.0)
    assert seg2.add(None, 0.0) == []
    (s,) = seg2.add(chunks_of(tube_points(0.0, 9.9, 100), 0.0, np.array([]))[0], 10.1)
    assert (s.index, s.partial) == (0, False)


def test_far_from_origin_points_keep_their_millimetres() -> None:
    # 10 km along the tube, chunks local to a chainage origin like the assembler's.
    base = 10_000.0
    points = tube_points(base - 1.0, base + 11.0, 5000, seed=5)
    chunks = chunks_of(points, base, np.arange(500, len(points), 500))
    seg = Segmenter([(base, base + 10.0)], overlap_m=0.5)
    segments, _ = run_through(seg, chunks)
    (s,) = segments
    assert np.abs(s.cloud.points[:, 0]).max() < 11.0  # local to the segment start
    order = np.argsort(s.cloud.fields["line"])
    expected = reference_cut(points, 0, [(base, base + 10.0)], 0.5)
    assert np.abs(s.cloud.absolute()[order] - points[expected]).max() < 1e-5


def test_points_for_a_segment_already_handed_out_are_counted_late() -> None:
    seg = Segmenter(BOUNDS, overlap_m=0.5)
    early = chunks_of(tube_points(0.0, 9.0, 100), 0.0, np.array([]))[0]
    assert seg.add(early, 9.0) == []
    (s,) = seg.add(None, 11.0)
    assert s.index == 0 and len(s.cloud) == 100
    late = chunks_of(tube_points(9.5, 9.9, 30, seed=9), 0.0, np.array([]))[0]
    assert seg.add(late, 11.2) == []
    assert seg.late_point_count == 30
    assert seg.open_segment_indices == [1]  # 9.5 to 9.9 is also segment 1's overlap


@settings(max_examples=25, deadline=None)
@given(
    cuts=st.lists(st.integers(1, 2999), max_size=40, unique=True),
    overlap=st.sampled_from([0.0, 0.25, 1.0]),
)
def test_how_the_points_are_chunked_does_not_change_the_segments(
    cuts: list[int], overlap: float
) -> None:
    points = tube_points(-0.5, 30.5, 3000, seed=11)
    bounds = [(0.0, 7.5), (7.5, 15.0), (18.0, 30.0)]  # with a gap between 15 and 18
    seg = Segmenter(bounds, overlap_m=overlap)
    segments, _ = run_through(seg, chunks_of(points, 0.0, np.array(sorted(cuts))))
    segments += seg.flush()
    assert [s.index for s in segments] == [0, 1, 2]
    for s in segments:
        check_against_reference(s, points, bounds, overlap)
    in_none = np.ones(len(points), bool)
    for k in range(3):
        in_none[reference_cut(points, k, bounds, overlap)] = False
    assert seg.unassigned_point_count == in_none.sum()


def test_streamed_assembly_then_segmenting_equals_assembling_everything_at_once() -> None:
    # A mover at 1 m/s past a 1.5 m tube; 20 Hz lines of 360 beams; odometry at 100 Hz.
    rng = np.random.default_rng(2)
    t_odo = np.arange(0.0, 12.0, 0.01)
    odometry = Odometry(t_odo, 100.0 + 1.0 * t_odo)
    lines = [
        ScanLine(t, -math.pi, 2 * math.pi / 360, rng.uniform(1.4, 1.6, 360).astype(np.float32))
        for t in np.arange(0.0, 11.9, 0.05)
    ]
    params = AssembleParams(pulse_rate_hz=7200.0)
    bounds = [(100.0 + 2.0 * k, 102.0 + 2.0 * k) for k in range(6)]

    whole = assemble(lines, odometry, params, chainage_origin_m=100.0)
    offline = Segmenter(bounds, overlap_m=0.3, start_chainage_m=100.0)
    expected = {s.index: s for s in offline.add(whole, 112.0) + offline.flush()}

    def stream_and_cut(watermark: bool) -> tuple[dict[int, Segment], Segmenter]:
        stream = StreamAssembler(params, chainage_origin_m=100.0)
        online = Segmenter(bounds, overlap_m=0.3, start_chainage_m=100.0)
        got: dict[int, Segment] = {}
        j = 0
        for k, t in enumerate(t_odo):
            stream.add_odometry(float(t), float(odometry.chainage_m[k]))
            while j < len(lines) and lines[j].timestamp_s <= t:
                stream.add_scan_line(lines[j])
                j += 1
            if k % 7:
                continue
            chunk = stream.drain()
            if watermark:
                # No later point can come from before the oldest line still pending (or, with
                # none pending, before the last line received): that is how far the data is.
                oldest = lines[j - stream.pending_lines] if stream.pending_lines else lines[j - 1]
                mover = float(np.interp(oldest.timestamp_s, t_odo, odometry.chainage_m))
            else:
                mover = float(odometry.chainage_m[k])  # the newest odometry: ahead of the data
            got.update((s.index, s) for s in online.add(chunk, mover))
        final = online.add(stream.drain(final=True), 112.0) + online.flush()
        got.update((s.index, s) for s in final)
        return got, online

    got, online = stream_and_cut(watermark=True)
    assert sorted(got) == sorted(expected) == list(range(6))
    for index, s in got.items():
        e = expected[index]
        assert s.partial == e.partial and len(s.cloud) == len(e.cloud) > 1000
        key_s = np.lexsort((s.cloud.fields["timestamp_s"], s.cloud.fields["line"]))
        key_e = np.lexsort((e.cloud.fields["timestamp_s"], e.cloud.fields["line"]))
        np.testing.assert_allclose(s.cloud.points[key_s], e.cloud.points[key_e], atol=1e-6)
    assert online.late_point_count == 0
    # Passing the newest odometry instead closes segments while their last line is pending:
    # the points that then arrive too late are counted, not silently lost.
    _, hasty = stream_and_cut(watermark=False)
    assert hasty.late_point_count > 0


def test_bad_arguments_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="shape"):
        Segmenter([1.0, 2.0])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="S > 0"):
        Segmenter(np.empty((0, 2)))
    with pytest.raises(ValueError, match="NaN"):
        Segmenter([(0.0, math.nan)])
    with pytest.raises(ValueError, match="segment 1 has start 5.0 >= end 5.0"):
        Segmenter([(0.0, 1.0), (5.0, 5.0)])
    with pytest.raises(ValueError, match="segments 0 and 1 overlap or are not sorted"):
        Segmenter([(0.0, 10.0), (9.0, 20.0)])
    with pytest.raises(ValueError, match="overlap_m"):
        Segmenter(BOUNDS, overlap_m=-0.1)
    with pytest.raises(ValueError, match="direction"):
        Segmenter(BOUNDS, direction=0)
    seg = Segmenter(BOUNDS)
    with pytest.raises(ValueError, match="mover_chainage_m"):
        seg.add(None, math.inf)
    seg.add(PointCloud(np.zeros((1, 3), np.float32), {"line": np.zeros(1)}), 0.0)
    with pytest.raises(ValueError, match="differ from the first chunk"):
        seg.add(PointCloud(np.zeros((1, 3), np.float32)), 0.0)
