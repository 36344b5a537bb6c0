"""Files for the field's tools: a comparison as LAS/LAZ or PLY with its deviation and labels,
a mover run as MCAP (ROS 2 LaserScan and Odometry, as Foxglove opens it).

A comparison's export is made once, from what the worker stored (the viewer artefact and the
anomaly rows), and kept as one of its artefacts; a run's MCAP is made from its journal, and kept
beside it once the run has ended (its journal no longer changes).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final, Literal

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.models import Anomaly, Artefact, Comparison
from backend.services.comparisons import artefact_of, stored_copy
from backend.services.stream import journal_frames, read_state, run_dir
from tubewatch.scan.protocol import (
    OdometryFrame,
    ProtocolError,
    RunHeader,
    ScanLineFrame,
    decode_frame,
)
from tubewatch.scan.types import Odometry, ScanLine

ExportFormat = Literal["las", "laz", "ply"]
MEDIA_TYPES: Final[dict[str, str]] = {
    "las": "application/vnd.las",
    "laz": "application/vnd.laszip",
    "ply": "application/octet-stream",
    "mcap": "application/octet-stream",
}


def anomaly_kinds(session: Session, comparison_id: int) -> dict[int, str]:
    """Each anomaly's index (the viewer artefact's label value) and kind."""
    rows = session.execute(
        sa.select(Anomaly.index, Anomaly.kind).where(Anomaly.comparison_id == comparison_id)
    ).all()
    return {int(index): str(kind) for index, kind in rows}


def comparison_export(
    ctx: ServiceContext, session: Session, comparison: Comparison, fmt: ExportFormat
) -> Artefact:
    """The comparison's export artefact in ``fmt``, made now if it is not stored yet."""
    from tubewatch.io.export import write_comparison
    from tubewatch.io.viewer import ViewerArtefact

    name = f"export-{fmt}"
    viewer = artefact_of(session, comparison, "viewer")  # 409 before it is done
    existing = session.scalar(
        sa.select(Artefact).where(Artefact.comparison_id == comparison.id, Artefact.name == name)
    )
    if existing is not None and ctx.storage.exists(existing.path):
        return existing
    with stored_copy(ctx, viewer.path, "the viewer artefact") as path:
        artefact = ViewerArtefact.read(path)
    kinds = anomaly_kinds(session, comparison.id)
    stored = ctx.storage.write(
        "artefacts", f".{fmt}", lambda path: write_comparison(path, artefact, kinds)
    )
    if existing is not None:
        session.delete(existing)
        session.flush()
    row = Artefact(
        comparison_id=comparison.id,
        name=name,
        path=stored.path,
        sha256=stored.sha256,
        size_bytes=stored.size_bytes,
        media_type=MEDIA_TYPES[fmt],
    )
    session.add(row)
    try:
        session.commit()
    except sa.exc.IntegrityError:  # another request made it at the same time: the same file
        session.rollback()
        found = session.scalar(
            sa.select(Artefact).where(
                Artefact.comparison_id == comparison.id, Artefact.name == name
            )
        )
        assert found is not None
        return found
    return row


@dataclass(frozen=True)
class RunExport:
    path: Path
    temporary: bool
    """True for a run still going: the caller removes the file once it is sent."""


def run_mcap(ctx: ServiceContext, run_id: str) -> RunExport:
    """A run's scan lines and odometry as one MCAP file (ROS 2 humble messages, CDR); a run
    whose clock starts below zero is shifted so its first stamp is zero.

    /scan sensor_msgs/msg/LaserScan, /odom nav_msgs/msg/Odometry (chainage as x), and the
    mount on /tf_static. 404 for an unknown run, 409 for one without odometry yet.
    """
    from tubewatch.io.rosbag import BagLayout, write_rosbag_ros2

    try:
        state = read_state(ctx, run_id)
    except ValueError:
        state = None
    if state is None:
        raise ServiceError(404, f"run {run_id!r} does not exist")
    directory = run_dir(ctx, run_id)
    kept = directory / "run.mcap"
    ended = bool(state.get("ended"))
    if ended and kept.is_file():
        return RunExport(kept, temporary=False)
    header = RunHeader.model_validate(state["header"])
    lines: list[ScanLine] = []
    times: list[float] = []
    chainage: list[float] = []
    attitude: list[tuple[float, float, float, float] | None] = []
    for _, raw in journal_frames(directory / "journal.bin"):
        try:
            frame = decode_frame(raw)
        except ProtocolError:
            continue  # the journal holds accepted frames only; a torn tail is not read
        if isinstance(frame, ScanLineFrame):
            lines.append(frame.line)
        elif isinstance(frame, OdometryFrame):
            times.append(frame.timestamp_s)
            chainage.append(frame.chainage_m)
            attitude.append(frame.attitude_wxyz)
    if not times:
        raise ServiceError(409, f"run {run_id!r} has no odometry yet: nothing to export")
    # ROS stamps cannot be negative; a run whose clock starts below zero is shifted to zero.
    shift = max(0.0, -min(times), -min((line.timestamp_s for line in lines), default=0.0))
    if shift:
        lines = [replace(line, timestamp_s=line.timestamp_s + shift) for line in lines]
        times = [t + shift for t in times]
    odometry = Odometry(
        np.asarray(times, dtype=np.float64),
        np.asarray(chainage, dtype=np.float64),
        np.asarray(attitude, dtype=np.float64) if all(a is not None for a in attitude) else None,
    )
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        bag = write_rosbag_ros2(
            Path(tmp) / "bag",
            lines,
            odometry,
            BagLayout(
                T_body_sensor=header.mount_matrix(),
                min_range_m=header.sensor.min_range_m,
                max_range_m=header.sensor.max_range_m,
            ),
            storage="mcap",
        )
        (written,) = sorted(bag.glob("*.mcap"))
        target = kept if ended else ctx.storage.temp_path(".mcap")
        os.replace(written, target)
    return RunExport(target, temporary=not ended)
