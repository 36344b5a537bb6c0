"""Where a scan file's x lies in the tube: the one rule the worker and the reports share.

Scans may come in tube coordinates (x is chainage: the reference's x-range lies within its
segment) or in segment coordinates (x starts at 0 at the segment's start). Anomaly chainages,
the deviation profile and the viewer's labels all add this shift to the files' own x.
"""

from __future__ import annotations


def file_to_tube_m(
    chainage_start_m: float, chainage_end_m: float, reference_bbox_x: tuple[float, float]
) -> float:
    """What to add to an x of the reference's file (and the core's chainages) for tube chainage.

    chainage_start_m, chainage_end_m: the segment's.  reference_bbox_x: (min, max) x of the
    reference scan's file.  0 when the centre of that range lies within the segment, else the
    segment's start.
    """
    centre = 0.5 * (reference_bbox_x[0] + reference_bbox_x[1])
    return 0.0 if chainage_start_m <= centre <= chainage_end_m else chainage_start_m
