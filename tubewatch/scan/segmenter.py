"""Real-time segmenting: cut a run's assembled points at segment boundaries by chainage.

A tube is compared segment by segment (a reference scan and comparison scans per segment).
While a run streams in, points arrive in chunks from the assembler; a segment is complete
once the mover has travelled past its far boundary plus an overlap, so that registration
has a margin of shared geometry at both ends. Only segments still open are held in memory.

Chainage is the tube frame's x (types.py): a point's chainage is ``origin[0] + points[:, 0]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tubewatch.scan.types import PointCloud


@dataclass(frozen=True, eq=False)
class Segment:
    """One cut segment.

    index: position of the segment in the boundaries given to the Segmenter.
    start_chainage_m, end_chainage_m: the segment's boundaries (start < end).
    overlap_m: the cloud also holds points this far beyond either boundary.
    cloud: points local to (start_chainage_m, 0, 0), float32, metres; fields carried along.
    partial: the run did not cover the segment from boundary to boundary plus overlap (it
        began inside it, or ended before leaving it).
    """

    index: int
    start_chainage_m: float
    end_chainage_m: float
    overlap_m: float
    cloud: PointCloud
    partial: bool

    @property
    def extended_range_m(self) -> tuple[float, float]:
        """The chainage range the cloud covers, overlap included."""
        return (self.start_chainage_m - self.overlap_m, self.end_chainage_m + self.overlap_m)


class Segmenter:
    """Feeds point chunks in, hands completed segments out.

    boundaries_m: (S, 2) segment (start, end) chainages in metres, sorted, not overlapping
        each other (gaps are allowed; points in gaps belong to no segment).
    overlap_m: each segment keeps points up to this far beyond its boundaries.
    direction: +1 if the mover's chainage grows, -1 if it shrinks.
    start_chainage_m: where the run began; a segment the run began inside of is partial.
        None: the first mover chainage passed to ``add``.
    """

    def __init__(
        self,
        boundaries_m: Sequence[tuple[float, float]] | NDArray[np.float64],
        overlap_m: float = 0.5,
        *,
        direction: int = 1,
        start_chainage_m: float | None = None,
    ) -> None:
        bounds = np.asarray(boundaries_m, dtype=np.float64)
        if bounds.ndim != 2 or bounds.shape[1] != 2 or len(bounds) == 0:
            raise ValueError(f"boundaries_m must have shape (S, 2) with S > 0, got {bounds.shape}")
        if not np.isfinite(bounds).all():
            raise ValueError("boundaries_m holds NaN or inf")
        if not (bounds[:, 0] < bounds[:, 1]).all():
            bad = int(np.flatnonzero(bounds[:, 0] >= bounds[:, 1])[0])
            raise ValueError(f"segment {bad} has start {bounds[bad, 0]} >= end {bounds[bad, 1]}")
        if not (bounds[1:, 0] >= bounds[:-1, 1]).all():
            bad = int(np.flatnonzero(bounds[1:, 0] < bounds[:-1, 1])[0])
            raise ValueError(
                f"segments {bad} and {bad + 1} overlap or are not sorted by chainage "
                f"({bounds[bad].tolist()} then {bounds[bad + 1].tolist()})"
            )
        if not (math.isfinite(overlap_m) and overlap_m >= 0.0):
            raise ValueError(f"overlap_m must be finite and >= 0, got {overlap_m}")
        if direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {direction}")
        if start_chainage_m is not None and not math.isfinite(start_chainage_m):
            raise ValueError(f"start_chainage_m must be finite, got {start_chainage_m}")
        self.boundaries_m = bounds
        self.overlap_m = float(overlap_m)
        self.direction = direction
        self.start_chainage_m = start_chainage_m
        # Extended ranges are sorted at both ends because the segments are sorted and disjoint.
        self._lo = bounds[:, 0] - self.overlap_m
        self._hi = bounds[:, 1] + self.overlap_m
        self._open: dict[int, list[PointCloud]] = {}
        self._progress_m: float | None = None  # farthest mover chainage along the travel
        self._field_names: frozenset[str] | None = None  # set by the first chunk
        self.late_point_count = 0
        """Points that arrived for a segment already handed out (the overlap was too small)."""
        self.unassigned_point_count = 0
        """Points outside every segment (before, after, between segments, or not finite)."""

    def add(self, chunk: PointCloud | None, mover_chainage_m: float) -> list[Segment]:
        """Add a chunk of assembled points and the mover's chainage; return completed segments.

        chunk: points (N, 3) in any local frame (its origin places it), or None if only the
            mover moved.
        mover_chainage_m: how far the *data* has got: no point added later may lie behind
            it in the travel direction (by more than the overlap). With a StreamAssembler
            that is the chainage at the start of the oldest line still pending, not the
            newest odometry, which runs ahead of the lines waiting for it. A segment is
            handed out once this passes its far boundary + overlap; points for it that
            arrive later are dropped and counted in ``late_point_count``.
        Returns completed segments in travel order, never empty ones.
        """
        if not math.isfinite(mover_chainage_m):
            raise ValueError(f"mover_chainage_m must be finite, got {mover_chainage_m}")
        if self.start_chainage_m is None:
            self.start_chainage_m = float(mover_chainage_m)
        if chunk is not None and len(chunk) > 0:
            self._check_fields(chunk)
            self._assign(chunk)
        travelled = self.direction * mover_chainage_m
        if self._progress_m is None or travelled > self._progress_m:
            self._progress_m = travelled
        return self._complete(final=False)

    def flush(self) -> list[Segment]:
        """End of run: every open segment, flagged partial, in travel order."""
        return self._complete(final=True)

    @property
    def open_segment_indices(self) -> list[int]:
        """Segments holding points not yet handed out."""
        return sorted(self._open)

    def _closed_mask(self) -> NDArray[np.bool_]:
        """(S,) True for segments the mover has travelled past (far boundary + overlap)."""
        if self._progress_m is None:
            return np.zeros(len(self.boundaries_m), dtype=bool)
        if self.direction > 0:
            return self._hi < self._progress_m
        return -self._lo < self._progress_m

    def _check_fields(self, chunk: PointCloud) -> None:
        names = frozenset(chunk.fields)
        if self._field_names is None:
            self._field_names = names
        elif names != self._field_names:
            raise ValueError(
                f"chunk fields {sorted(names)} differ from the first chunk's "
                f"{sorted(self._field_names)}"
            )

    def _assign(self, chunk: PointCloud) -> None:
        chainage = chunk.points[:, 0].astype(np.float64) + chunk.origin[0]
        finite = chunk.finite_mask
        assigned = np.zeros(len(chainage), dtype=bool)
        if not finite.any():
            self.unassigned_point_count += len(chainage)
            return
        # Candidate segments: those whose extended range [lo, hi) meets the chunk's chainages.
        first = int(np.searchsorted(self._hi, chainage[finite].min(), side="right"))
        last = int(np.searchsorted(self._lo, chainage[finite].max(), side="right"))
        closed = self._closed_mask()
        for index in range(first, last):
            inside = finite & (chainage >= self._lo[index]) & (chainage < self._hi[index])
            if not inside.any():
                continue
            assigned |= inside
            if closed[index]:
                self.late_point_count += int(inside.sum())
                continue
            piece = chunk.select(inside)
            # Rebase in float64 before float32 so far-away origins keep their millimetres.
            offset = piece.origin - np.array([self.boundaries_m[index, 0], 0.0, 0.0])
            local = (piece.points.astype(np.float64) + offset).astype(np.float32)
            self._open.setdefault(index, []).append(
                PointCloud(local, dict(piece.fields), np.array([self.boundaries_m[index, 0], 0, 0]))
            )
        self.unassigned_point_count += int((~assigned).sum())

    def _complete(self, *, final: bool) -> list[Segment]:
        closed = self._closed_mask()
        done = [i for i in self._open if final or closed[i]]
        done.sort(reverse=self.direction < 0)
        return [self._finish(i, partial=final or self._began_inside(i)) for i in done]

    def _began_inside(self, index: int) -> bool:
        """The run started past the segment's near boundary, so its beginning is missing."""
        assert self.start_chainage_m is not None
        start, end = self.boundaries_m[index]
        if self.direction > 0:
            return bool(self.start_chainage_m > start)
        return bool(self.start_chainage_m < end)

    def _finish(self, index: int, *, partial: bool) -> Segment:
        pieces = self._open.pop(index)
        names = pieces[0].fields.keys()
        points = np.concatenate([p.points for p in pieces])
        fields = {name: np.concatenate([p.fields[name] for p in pieces]) for name in names}
        start, end = self.boundaries_m[index]
        cloud = PointCloud(points, fields, np.array([start, 0.0, 0.0]), width=len(points))
        return Segment(index, float(start), float(end), self.overlap_m, cloud, partial)
