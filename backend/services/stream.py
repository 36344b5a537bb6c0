"""Server side of the mover stream: journal, assemble, cut into segments, store as scans.

Durability (docs/stream-protocol.md, "Acknowledgement and resume"): every accepted frame is
appended to the run's journal, ``<data_dir>/runs/<run_id>/journal.bin`` (the raw frames, back to
back), and the journal is fsync'd before the ACK that covers it. Journals live in the store's
local spool (the data directory) with either backend: an object store cannot append, and a PUT
per ACK would put its latency on the mover's link (``backend.core.storage``). The scans cut
from a run go to the store, local or S3, like uploads. The run's state (header, tube,
segments done, mover chainage) is ``state.json`` next to it, replaced atomically (temp + rename).
Everything else (validator, assembler, segmenter) is derived from the journal: a process that
does not hold the run in memory (a restart, another API process) replays the journal first.
A segment is stored once per run: before storing, the database is asked for a scan with this
``mover_run_id`` in this segment (so a replay after a crash stores nothing twice). One
connection works on a run at a time (an exclusive lock on ``runs/<run_id>/lock``).

Completed segments are written as PCD files and added with
:func:`backend.services.scans.add_scan` (the upload's path once its file is read):
content-addressed, ``kind=auto`` (the first run of a segment gives its reference, later runs
comparisons, which are queued at once). Segments the run did not cover from boundary to
boundary plus overlap (``partial``) are not stored: a partial reference would make every later
comparison report the missing stretch; they are listed in the run's state instead.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import sqlalchemy as sa

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.core.storage import sha256_of
from backend.models import ApiToken, Comparison, Scan, Segment, Tube
from backend.services.comparisons import enqueue
from backend.services.metrics import StreamMetrics
from backend.services.scanfiles import describe_cloud
from backend.services.scans import ScanFile, ScanMeta, add_scan
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.protocol import (
    HEADER,
    HEADER_SIZE,
    RUN_ID_PATTERN,
    EndOfRunFrame,
    ErrorCode,
    Frame,
    OdometryFrame,
    ProtocolError,
    RunHeader,
    RunHeaderFrame,
    ScanLineFrame,
    StreamState,
    StreamValidator,
    decode_frame,
    encode_run,
    header_for_rosbag,
)

if TYPE_CHECKING:
    from tubewatch.io.rosbag import RosbagRun

log = logging.getLogger(__name__)

RUNS_DIR = "runs"
SEGMENT_OVERLAP_M = 0.5
"""Each stored segment holds points this far beyond both boundaries (registration margin)."""
LOCK_WAIT_S = 10.0
"""How long a new connection waits for the run's previous connection to let go."""


class StreamRefusedError(Exception):
    """The run cannot go on; ``code`` and ``message`` become the ERROR frame."""

    def __init__(self, code: ErrorCode, message: str, *, retryable: bool = False) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message
        self.retryable = retryable


def _now() -> str:
    return datetime.now(UTC).isoformat()


def runs_root(ctx: ServiceContext) -> Path:
    """Where this process's run journals are: the store's local spool, whatever the backend."""
    return ctx.storage.spool / RUNS_DIR


def run_dir(ctx: ServiceContext, run_id: str) -> Path:
    if not RUN_ID_PATTERN.match(run_id):  # the header validator has checked it; paths need it too
        raise ValueError(f"unsafe run id {run_id!r}")
    return runs_root(ctx) / run_id


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Replace ``path`` with ``data`` as JSON: a reader sees the old or the new file, whole."""
    temp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with temp.open("w", encoding="utf-8") as f:
        json.dump(data, f, separators=(",", ":"))
        f.flush()
        os.fsync(f.fileno())
    os.replace(temp, path)


def read_state(ctx: ServiceContext, run_id: str) -> dict[str, Any] | None:
    try:
        path = run_dir(ctx, run_id) / "state.json"
        state: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        return state
    except (ValueError, FileNotFoundError):
        return None


def journal_frames(path: Path) -> Iterator[tuple[int, bytes]]:
    """(end offset, frame bytes) of every whole frame in a journal; a torn tail is not read."""
    if not path.exists():
        return
    with path.open("rb") as f:
        offset = 0
        while len(head := f.read(HEADER_SIZE)) == HEADER_SIZE:
            payload = f.read(HEADER.unpack_from(head)[5])
            if len(payload) < HEADER.unpack_from(head)[5]:
                return
            offset += HEADER_SIZE + len(payload)
            yield offset, head + payload


@dataclass
class CutSegment:
    """A segment the segmenter handed out, with the database segment it belongs to."""

    segment_id: int
    name: str
    partial: bool
    cloud: Any  # tubewatch.scan.types.PointCloud, local to the segment start
    reason: str = ""
    """Why a partial segment is partial, in words an operator reads."""


@dataclass
class RunIngest:
    """One run in one process: validator, assembler and segmenter, fed in sequence order."""

    ctx: ServiceContext
    header: RunHeader
    tube_id: int
    token_id: int | None
    segments: list[tuple[int, str, float, float]]  # (id, name, start m, end m), by chainage
    state: dict[str, Any]
    storer: ThreadPoolExecutor
    """Stores cut segments while the connection goes on receiving (the ACK does not wait)."""
    validator: StreamValidator = field(default_factory=StreamValidator)
    journal_bytes: int = 0
    _line_times: deque[float] = field(default_factory=deque)
    _odometry: deque[tuple[float, float]] = field(default_factory=deque)
    _stores: list[Future[None]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    broken: bool = False
    """A segment could not be stored: the next connection rebuilds the run from the journal."""
    metrics: StreamMetrics = field(default_factory=StreamMetrics)

    def __post_init__(self) -> None:
        from tubewatch.scan.assemble import StreamAssembler
        from tubewatch.scan.segmenter import Segmenter

        self.assembler = StreamAssembler(
            self.header.assemble_params(),
            chainage_origin_m=float(np.floor(self.header.start_chainage_m)),
        )
        self.segmenter = Segmenter(
            [(s[2], s[3]) for s in self.segments],
            overlap_m=SEGMENT_OVERLAP_M,
            direction=self.header.direction,
            start_chainage_m=self.header.start_chainage_m,
        )
        self.validator.check(RunHeaderFrame(0, self.header))

    @property
    def dir(self) -> Path:
        return run_dir(self.ctx, self.header.run_id)

    @property
    def last_stored_sequence(self) -> int:
        return self.validator.state.next_sequence - 1

    @property
    def ended(self) -> bool:
        return self.validator.state.ended

    def new_connection_validator(self) -> StreamValidator:
        """A validator for the next connection, continuing this run's stream rules."""
        validator = StreamValidator(self.validator.state)
        validator.check(RunHeaderFrame(0, self.header))
        return validator

    # --- journal -----------------------------------------------------------------------

    def append(self, frames: list[bytes]) -> None:
        """Append frames to the journal and fsync it: after this they survive a crash."""
        path = self.dir / "journal.bin"
        with path.open("r+b" if path.exists() else "wb") as f:
            # Cut a torn tail (a crash mid-write) so the new frames follow the last whole one.
            f.truncate(self.journal_bytes)
            f.seek(self.journal_bytes)
            for frame in frames:
                f.write(frame)
            f.flush()
            os.fsync(f.fileno())
            self.journal_bytes = f.tell()

    def replay_journal(self) -> None:
        """Rebuild the in-memory state from the journal (storing what is not stored yet)."""
        batch: list[Frame] = []
        for end, raw in journal_frames(self.dir / "journal.bin"):
            frame = decode_frame(raw)
            if self.validator.check(frame):
                batch.append(frame)
            self.journal_bytes = end
            if len(batch) >= 2000:
                self.process(batch)
                batch = []
        self.process(batch)
        self._finish_if_ended()

    # --- assembling and cutting --------------------------------------------------------

    def process(self, frames: Iterable[Frame]) -> None:
        """Feed validated frames to the assembler and segmenter; store completed segments."""
        ended = False
        lines = 0
        mover_chainage_m = self.state.get("mover_chainage_m")
        for frame in frames:
            if isinstance(frame, OdometryFrame):
                self.assembler.add_odometry(
                    frame.timestamp_s, frame.chainage_m, frame.attitude_wxyz
                )
                self._odometry.append((frame.timestamp_s, frame.chainage_m))
                mover_chainage_m = frame.chainage_m
            elif isinstance(frame, ScanLineFrame):
                self.assembler.add_scan_line(frame.line)
                self._line_times.append(frame.line.timestamp_s)
                lines += 1
            elif isinstance(frame, EndOfRunFrame):
                ended = True
        chunk = self.assembler.drain(final=ended)
        cut = self.segmenter.add(chunk, self._watermark_chainage())
        if ended:
            cut += self.segmenter.flush()
        for seg in cut:
            sid, name = self.segments[seg.index][:2]
            reason = self._partial_reason(seg, mover_chainage_m, ended) if seg.partial else ""
            self._store(CutSegment(sid, name, seg.partial, seg.cloud, reason))
        with self._lock:
            self.state["points"] = self.state.get("points", 0) + len(chunk)
            self.state["scan_lines"] = self.state.get("scan_lines", 0) + lines
            self.state["mover_chainage_m"] = mover_chainage_m
            self.state["last_stored_sequence"] = self.last_stored_sequence
            self.state["stream"] = _state_dict(self.validator.state)
            self.state["open_segment_ids"] = [
                self.segments[i][0] for i in self.segmenter.open_segment_indices
            ]
            self.state["updated_at"] = _now()

    def _partial_reason(self, seg: Any, mover_chainage_m: float | None, ended: bool) -> str:
        """Why the segmenter left a segment partial (tubewatch.scan.segmenter's two cases)."""
        start, end, overlap = seg.start_chainage_m, seg.end_chainage_m, seg.overlap_m
        forward = self.header.direction > 0
        near, far = (start, end) if forward else (end, start)
        need = far + overlap if forward else far - overlap
        began = self.header.start_chainage_m
        reasons = []
        if (began > near) if forward else (began < near):
            reasons.append(
                f"the run began at {began:.3f} m, inside the segment ({start:g} to {end:g} m), "
                "so its start is missing"
            )
        if ended:
            at = f"at {mover_chainage_m:.3f} m" if mover_chainage_m is not None else ""
            reasons.append(
                f"the run ended {at} before {need:.3f} m (the segment's end {far:g} m "
                f"{'plus' if forward else 'minus'} the {overlap:g} m overlap registration "
                "needs)"
            )
        return "; ".join(reasons) or "not covered from boundary to boundary"

    def _watermark_chainage(self) -> float:
        """Chainage of the oldest line still pending: no later point lies behind it."""
        pending = self.assembler.pending_lines
        while len(self._line_times) > max(pending, 1):
            self._line_times.popleft()
        if not self._odometry:
            return self.header.start_chainage_m
        t = self._line_times[0] if self._line_times else self._odometry[-1][0]
        # Keep the odometry from the last sample at or before t (interpolation needs it).
        while len(self._odometry) > 1 and self._odometry[1][0] <= t:
            self._odometry.popleft()
        ts = np.array([o[0] for o in self._odometry])
        ch = np.array([o[1] for o in self._odometry])
        return float(np.interp(t, ts, ch))

    def _store(self, cut: CutSegment) -> None:
        done = self.state.setdefault("segments", {})
        key = str(cut.segment_id)
        entry: dict[str, Any] = {
            "segment_id": cut.segment_id,
            "name": cut.name,
            "points": len(cut.cloud),
            "partial": cut.partial,
            "cut_at": _now(),
        }
        if len(cut.cloud):
            x = cut.cloud.points[:, 0].astype(np.float64) + float(cut.cloud.origin[0])
            entry["covered_m"] = [round(float(x.min()), 3), round(float(x.max()), 3)]
        with self._lock:
            if cut.partial:
                entry.update(
                    stored=False, reason=cut.reason, note=f"partial, not stored: {cut.reason}"
                )
                if key not in done:  # a replay of the journal cuts it again
                    self.metrics.segments.labels("partial").inc()
                done.setdefault(key, entry)
                return
            if done.get(key, {}).get("stored"):
                return

        def work() -> None:
            try:
                stored = store_segment(self.ctx, self.header, cut, self.token_id)
                entry.update(stored)
                if "stored_at" in stored:  # a new scan, not one a replay found stored before
                    self.metrics.segments.labels("stored").inc()
                elif not stored["stored"]:
                    self.metrics.segments.labels("failed").inc()
            except Exception:
                log.exception("could not store segment %s of run %s", key, self.header.run_id)
                entry.update(stored=False, note="storing failed; retried on the next connection")
                self.metrics.segments.labels("failed").inc()
                self.broken = True
            with self._lock:
                done[key] = entry
            self.save_state()

        self._stores.append(self.storer.submit(work))

    def wait_for_stores(self) -> None:
        """Block until every cut segment is stored (the END_OF_RUN ACK waits for this)."""
        for future in self._stores:
            future.result()
        self._stores = [f for f in self._stores if not f.done()]
        if self.broken:
            raise RuntimeError(f"a segment of run {self.header.run_id} could not be stored")

    def commit(self, raw: list[bytes], frames: list[Frame], after: StreamState) -> None:
        """Journal (fsync), then assemble and store: ``after`` is the stream state past them."""
        before = self.journal_bytes
        self.append(raw)
        self.validator = StreamValidator(after)
        try:
            self.process(frames)
        except ValueError as err:
            # The assembler refused what the validator let through (e.g. attitude on some
            # odometry only): take the frames out of the journal again, so a replay works.
            with (self.dir / "journal.bin").open("r+b") as f:
                f.truncate(before)
                os.fsync(f.fileno())
            self.journal_bytes = before
            raise ProtocolError(ErrorCode.BAD_VALUE, str(err)) from err
        self.metrics.journalled(raw, frames)
        self._finish_if_ended()
        self.save_state()

    def _finish_if_ended(self) -> None:
        """After END_OF_RUN: wait for the stores, then say the run is complete."""
        if self.ended:
            self.wait_for_stores()
            with self._lock:
                self.state["ended"] = True

    def save_state(self) -> None:
        with self._lock:
            write_json_atomic(self.dir / "state.json", self.state)


def _state_dict(state: StreamState) -> dict[str, Any]:
    return {
        "next_sequence": state.next_sequence,
        "last_scan_time_s": state.last_scan_time_s,
        "last_odometry_time_s": state.last_odometry_time_s,
        "ended": state.ended,
    }


def _canonical(cloud: Any) -> Any:
    """The points in (line, time) order, so a segment's file does not depend on batching."""
    from tubewatch.scan.types import PointCloud

    fields = cloud.fields
    if "line" not in fields or "timestamp_s" not in fields:
        return cloud
    order = np.lexsort((fields["timestamp_s"], fields["line"]))
    return PointCloud(
        cloud.points[order],
        {k: v[order] for k, v in fields.items()},
        cloud.origin,
        width=len(order),
    )


def _header_geometry(header: RunHeader) -> ScannerGeometry | None:
    """The geometry a run's header gives its scans (source ``given``); None if it cannot."""
    try:
        return ScannerGeometry.from_spec(header.sensor_spec())
    except ValueError as err:  # e.g. a mount translation beyond any tube: not a usable axis
        log.warning("run %s: no scanner geometry from its header: %s", header.run_id, err)
        return None


def store_segment(
    ctx: ServiceContext, header: RunHeader, cut: CutSegment, token_id: int | None
) -> dict[str, Any]:
    """Store one cut segment as a scan of its segment, once per run; queue its comparison."""
    from tubewatch.io import write_point_cloud

    with ctx.sessions() as session:
        existing = session.scalar(
            sa.select(Scan).where(
                Scan.mover_run_id == header.run_id, Scan.segment_id == cut.segment_id
            )
        )
        if existing is not None:
            return {"stored": True, "scan_id": existing.id, "kind": existing.kind}
        segment = session.get(Segment, cut.segment_id)
        token = session.get(ApiToken, token_id) if token_id is not None else None
        if segment is None or token is None:
            return {"stored": False, "note": "the segment or the mover's token has gone"}
        cloud = _canonical(cut.cloud)
        with ctx.storage.temp_file(".pcd") as temp:
            write_point_cloud(temp, cloud)
            file = ScanFile(
                temp_path=temp,
                filename=f"{header.run_id}-{cut.name}.pcd",
                sha256=sha256_of(temp),
                size_bytes=temp.stat().st_size,
                info=describe_cloud(cloud, "pcd"),
            )
            meta = ScanMeta(
                kind="auto",
                mover_run_id=header.run_id,
                sensor=header.sensor.model_dump(mode="json"),
                geometry=_header_geometry(header),
            )
            added = add_scan(ctx, session, segment, file, meta, token)
    if added.comparison_id is not None:
        enqueue(ctx, added.comparison_id)
    return {
        "stored": True,
        "scan_id": added.answer.id,
        "kind": added.answer.kind,
        "duplicate": added.answer.duplicate,
        "comparison_id": added.comparison_id,
        "stored_at": _now(),
    }


# --- opening a run ---------------------------------------------------------------------


class RunRegistry:
    """The runs one API holds in memory, which of them are connected now, the file locks of
    the connected ones, the thread that stores their cut segments, and the metrics their
    streams count on (the app's registry: ``app.state.runs``)."""

    def __init__(self, metrics: StreamMetrics | None = None) -> None:
        self._runs: dict[tuple[Path, str], RunIngest] = {}  # by spool directory and run id
        self._guard = threading.Lock()
        self.connected: set[str] = set()
        """Run ids with a live connection or bag replay (the dashboard's "connected")."""
        self.storer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="segment-store")
        self.metrics = metrics if metrics is not None else StreamMetrics()
        self.metrics.active_runs.set_function(lambda: len(self.connected))

    def close(self) -> None:
        """Finish the stores under way (at the API's shutdown)."""
        self.storer.shutdown(wait=True)

    @contextlib.contextmanager
    def lock(self, ctx: ServiceContext, run_id: str) -> Iterator[None]:
        """Exclusive use of a run across processes (waits for a dropped connection to let go)."""
        directory = run_dir(ctx, run_id)
        directory.mkdir(parents=True, exist_ok=True)
        with (directory / "lock").open("a+") as f:
            deadline = time.monotonic() + LOCK_WAIT_S
            while True:
                try:
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise StreamRefusedError(
                            ErrorCode.SERVER_ERROR,
                            f"run {run_id} is busy on another connection; try again",
                            retryable=True,
                        ) from None
                    time.sleep(0.05)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def open(self, ctx: ServiceContext, header: RunHeader, token_id: int | None) -> RunIngest:
        """The run for ``header`` (call with the run's lock held): known, rebuilt, or new."""
        state = read_state(ctx, header.run_id)
        directory = run_dir(ctx, header.run_id)
        if state is not None and state["header"] != header.model_dump(mode="json"):
            raise StreamRefusedError(
                ErrorCode.RUN_MISMATCH,
                f"run {header.run_id} is known with a different header "
                f"(tube {state['header']['tube_id']!r}); use a new run id",
            )
        if state is not None:
            check_run_owner(state, header.run_id, token_id)
        else:
            check_run_quota(ctx, token_id)
        journal = directory / "journal.bin"
        journal_size = journal.stat().st_size if journal.exists() else 0
        with self._guard:
            run = self._runs.get((ctx.storage.spool, header.run_id))
        if run is not None and run.journal_bytes == journal_size and not run.broken:
            return run
        tube_id, segments = _tube_segments(ctx, header.tube_id)
        if state is None:
            state = {
                "run_id": header.run_id,
                "header": header.model_dump(mode="json"),
                "tube_id": tube_id,
                "started_at": _now(),
                "source": header.source,
                "token_id": token_id,
                "segments": {},
            }
        run = RunIngest(
            ctx, header, tube_id, token_id, segments, state, self.storer, metrics=self.metrics
        )
        run.replay_journal()  # frames stored before a restart (or by another process)
        run.save_state()
        with self._guard:
            self._runs[(ctx.storage.spool, header.run_id)] = run
        return run

    def forget(self, ctx: ServiceContext, run_id: str) -> None:
        """Drop a finished run from memory (its files stay)."""
        with self._guard:
            self._runs.pop((ctx.storage.spool, run_id), None)


def check_run_owner(state: dict[str, Any], run_id: str, token_id: int | None) -> None:
    """A run goes on only with the token that started it (runs before this rule have none)."""
    owner = state.get("token_id")
    if owner is not None and owner != token_id:
        raise StreamRefusedError(
            ErrorCode.RUN_MISMATCH,
            f"run {run_id} was started with another token; a run continues only with the "
            "token that started it (use a new run id)",
        )


def runs_started_since(ctx: ServiceContext, token_id: int | None, since: datetime) -> int:
    """How many runs ``token_id`` started at or after ``since`` (from the runs' state files)."""
    cutoff = since.isoformat()
    return sum(
        1
        for s in list_run_states(ctx)
        if s.get("token_id") == token_id and str(s.get("started_at", "")) >= cutoff
    )


def check_run_quota(ctx: ServiceContext, token_id: int | None) -> None:
    """Refuse a new run when the token has started its day's worth already."""
    limit = ctx.settings.runs_per_token_per_day
    if token_id is None:
        return
    started = runs_started_since(ctx, token_id, datetime.now(UTC) - timedelta(days=1))
    if started >= limit:
        raise StreamRefusedError(
            ErrorCode.RATE_LIMITED,
            f"this token has started {started} runs in the last 24 h; the quota is {limit}",
        )


def _tube_segments(
    ctx: ServiceContext, tube_ref: str
) -> tuple[int, list[tuple[int, str, float, float]]]:
    """The tube a header names (its id, or else its name) and its segments by chainage."""
    with ctx.sessions() as session:
        tube = session.get(Tube, int(tube_ref)) if tube_ref.isdigit() else None
        if tube is None:
            tube = session.scalar(sa.select(Tube).where(Tube.name == tube_ref))
        if tube is None:
            raise StreamRefusedError(ErrorCode.BAD_HEADER, f"tube_id {tube_ref!r}: no such tube")
        rows = session.scalars(
            sa.select(Segment).where(Segment.tube_id == tube.id).order_by(Segment.chainage_start_m)
        ).all()
        if not rows:
            raise StreamRefusedError(
                ErrorCode.BAD_HEADER, f"tube {tube.id} ({tube.name!r}) has no segments to cut into"
            )
        return tube.id, [(s.id, s.name, s.chainage_start_m, s.chainage_end_m) for s in rows]


# --- a whole bag over REST --------------------------------------------------------------

ACK_EVERY_FRAMES = 2000
"""Frames journalled in one batch (the WebSocket route acknowledges at this count too)."""
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def read_bag(path: Path, tube_id: int, filename: str) -> tuple[RosbagRun, RunHeader]:
    """A bag's scan lines and odometry and the run header that describes them; 422 naming the
    problem when the bag is not usable."""
    from tubewatch.io.rosbag import RosbagError, read_rosbag

    try:
        bag = read_rosbag(path)
        header = header_for_rosbag(bag, tube_id=str(tube_id), source=f"rosbag:{filename}")
    except (RosbagError, ValueError, OSError) as err:
        # The reader names the file it read: say the client's name, not the server's path.
        reason = str(err).replace(str(path), filename).replace(str(path.parent), "")[:500]
        raise ServiceError(422, f"not a usable ROS bag: {reason}", problem="bad-bag") from err
    return bag, header


def replay_bag(
    ctx: ServiceContext, runs: RunRegistry, bag: RosbagRun, header: RunHeader, token_id: int
) -> None:
    """Feed a bag's frames to its run, in batches, as the WebSocket route would (a thread)."""
    run: RunIngest | None = None
    try:
        with runs.lock(ctx, header.run_id):
            runs.connected.add(header.run_id)
            run = runs.open(ctx, header, token_id)
            validator = run.new_connection_validator()
            raw: list[bytes] = []
            frames: list[Frame] = []
            for data in encode_run(bag.lines, bag.odometry):
                frame = decode_frame(data)
                if not validator.check(frame):
                    continue
                raw.append(data)
                frames.append(frame)
                if len(raw) >= ACK_EVERY_FRAMES or isinstance(frame, EndOfRunFrame):
                    run.commit(raw, frames, validator.state)
                    raw, frames = [], []
            runs.forget(ctx, header.run_id)
    except (StreamRefusedError, ProtocolError) as err:
        runs.metrics.refused(err.code)
        record_error(run, StreamRefusedError(err.code, err.message))
    except Exception as err:
        log.exception("replay of bag run %s failed", header.run_id)
        runs.forget(ctx, header.run_id)
        runs.metrics.refused(ErrorCode.SERVER_ERROR)
        record_error(run, StreamRefusedError(ErrorCode.SERVER_ERROR, str(err)))
    finally:
        runs.connected.discard(header.run_id)


def record_error(run: RunIngest | None, err: StreamRefusedError) -> None:
    """Keep why a run stopped in its state (the dashboard shows it)."""
    if run is not None:
        run.state["error"] = f"{err.code.name}: {err.message}"
        with contextlib.suppress(OSError):
            write_json_atomic(run.dir / "state.json", run.state)


# --- the run listing for the dashboard -------------------------------------------------


def run_summary(ctx: ServiceContext, state: dict[str, Any], live: bool) -> dict[str, Any]:
    """What the dashboard shows of one run (state file + the comparisons in the database)."""
    run_id = state["run_id"]
    with ctx.sessions() as session:
        rows = session.execute(
            sa.select(Scan.id, Scan.segment_id, Scan.kind, Comparison.id, Comparison.status)
            .outerjoin(Comparison, Comparison.scan_id == Scan.id)
            .where(Scan.mover_run_id == run_id)
            .order_by(Scan.id)
        ).all()
    statuses = [r[4] for r in rows if r[3] is not None]
    segments = sorted(state.get("segments", {}).values(), key=lambda s: s.get("cut_at", ""))
    by_scan = {r[0]: (r[3], r[4]) for r in rows}
    for s in segments:
        if s.get("scan_id") in by_scan:
            s.update(
                comparison_id=by_scan[s["scan_id"]][0],
                comparison_status=by_scan[s["scan_id"]][1],
            )
    header = state["header"]
    partial = [
        {"segment_id": s["segment_id"], "name": s["name"], "reason": s.get("reason", s.get("note"))}
        for s in segments
        if s.get("partial")
    ]
    stored = sum(1 for s in segments if s.get("stored"))
    ended = bool(state.get("ended"))
    warning = None
    if partial:
        left = "; ".join(f"segment {p['name']}: {p['reason']}" for p in partial)
        warning = (
            f"stored nothing: every segment was left partial ({left})"
            if ended and stored == 0
            else f"{len(partial)} segment(s) left partial and not stored ({left})"
        )
    return {
        "run_id": run_id,
        "tube_id": state["tube_id"],
        "source": state.get("source", ""),
        "direction": header["direction"],
        "start_chainage_m": header["start_chainage_m"],
        "mover_chainage_m": state.get("mover_chainage_m"),
        "last_stored_sequence": state.get("last_stored_sequence", 0),
        "scan_lines": state.get("scan_lines", 0),
        "points": state.get("points", 0),
        "ended": ended,
        "connected": live,
        "error": state.get("error"),
        "started_at": state.get("started_at"),
        "updated_at": state.get("updated_at"),
        "segments_done": stored,
        "segments_partial": len(partial),
        "partial_segments": partial,
        "warning": warning,
        "open_segment_ids": state.get("open_segment_ids", []),
        "comparisons_queued": sum(1 for st in statuses if st in ("queued", "running")),
        "comparisons_done": sum(1 for st in statuses if st == "done"),
        "comparisons_failed": sum(1 for st in statuses if st == "failed"),
        "segments": segments,
    }


def list_run_states(ctx: ServiceContext) -> list[dict[str, Any]]:
    """Every run's state file, newest first."""
    root = runs_root(ctx)
    if not root.is_dir():
        return []
    states = [read_state(ctx, d.name) for d in root.iterdir() if d.is_dir()]
    found = [s for s in states if s is not None]
    return sorted(found, key=lambda s: s.get("started_at", ""), reverse=True)
