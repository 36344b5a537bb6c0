"""Uploads: streamed, validated by the core's strict readers; a bad file is 422 with the reason
and leaves nothing behind (no scan row, no stored file, no temp file)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.core.storage import LocalStorage
from backend.models import Comparison, Scan
from tests.backend.scenes import tube_scan
from tests.backend.stack import Stack, auth, cloud_bytes, make_segment, upload

SMALL = tube_scan(seed=21, length_m=1.0)


@pytest.fixture()
def segment(client: TestClient, tokens: dict[str, str]) -> dict:
    return make_segment(client, tokens["admin"])


def _stored(stack: Stack) -> tuple[list[str], list[str]]:
    storage = stack.storage()
    return storage.files("scans"), sorted(p.name for p in storage.tmp_dir.iterdir())


def _bad_cases(tmp: Path) -> Iterator[tuple[str, bytes, str, str | None, str]]:
    """(case, content, filename, kind, words expected in the reason)."""
    good = cloud_bytes(SMALL, ".pcd")
    header_end = good.index(b"DATA binary\n") + len(b"DATA binary\n")
    yield "malformed PCD", b"VERSION 0.7\nFIELDS x y z\nGARBAGE\n", "a.pcd", "reference", "PCD"
    yield "truncated PCD", good[: header_end + 1000], "t.pcd", "reference", "PCD"
    yield "empty file", b"", "e.pcd", "reference", "empty"
    yield "unknown format", good, "scan.obj", "reference", "unknown point-cloud format"
    yield "no extension", good, "scan", "reference", "unknown point-cloud format"
    yield "wrong kind", good, "k.pcd", "baseline", "wrong kind 'baseline'"
    yield "PLY named PCD", cloud_bytes(SMALL, ".ply", tmp), "p.pcd", "reference", "PCD"
    yield "truncated PLY", cloud_bytes(SMALL, ".ply", tmp)[:5000], "p.ply", "reference", "PLY"
    yield "garbage LAS", b"LASF" + b"\x00" * 300, "g.las", "reference", "LAS"
    nan = cloud_bytes(tube_scan(seed=1, length_m=0.05).select(slice(0, 0)), ".pcd")
    yield "no points", nan, "n.pcd", "reference", "no finite points"


def test_bad_uploads_are_422_with_the_reason_and_store_nothing(
    client: TestClient, stack: Stack, tokens: dict[str, str], segment: dict, tmp_path: Path
) -> None:
    before = _stored(stack)
    for case, content, filename, kind, words in _bad_cases(tmp_path):
        r = upload(client, tokens["mover"], segment["id"], content, filename=filename, kind=kind)
        assert r.status_code == 422, (case, r.status_code, r.text)
        assert words.lower() in r.json()["detail"].lower(), (case, r.json()["detail"])
        assert stack.count(Scan, Scan.segment_id == segment["id"]) == 0, case
        assert _stored(stack) == before, case


def test_bad_metadata_and_bodies_are_refused(
    client: TestClient, stack: Stack, tokens: dict[str, str], segment: dict
) -> None:
    good = cloud_bytes(SMALL)
    mover = tokens["mover"]
    before = _stored(stack)
    cases = [
        ({"captured_at": "yesterday"}, "captured_at"),
        ({"sensor": "{not json"}, "sensor is not valid JSON"),
        ({"sensor": "[1, 2]"}, "JSON object"),
        ({"colour": "red"}, "unknown form fields: colour"),
    ]
    for extra, words in cases:
        r = upload(client, mover, segment["id"], good, extra=extra)
        assert r.status_code == 422 and words in r.json()["detail"], (extra, r.text)
    url = f"/api/v1/segments/{segment['id']}/scans"
    r = client.post(url, headers=auth(mover), json={"file": "x"})
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    assert r.json()["type"] == "urn:tubewatch:problem:unsupported-media-type"
    r = client.post(
        url, headers=auth(mover), data={"kind": "reference"}, files={"other": ("a", b"1")}
    )
    assert r.status_code == 422 and "no 'file' part" in r.json()["detail"]
    # A body cut off before the closing boundary (a dropped connection).
    boundary = "tw-boundary"
    body = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.pcd"\r\n\r\n'
    ).encode() + good[:2000]
    r = client.post(
        url,
        headers={**auth(mover), "Content-Type": f"multipart/form-data; boundary={boundary}"},
        content=body,
    )
    assert r.status_code == 422 and "closing boundary" in r.json()["detail"]
    assert stack.count(Scan, Scan.segment_id == segment["id"]) == 0
    assert _stored(stack) == before


def test_too_large_uploads_are_refused_while_streaming(
    client: TestClient, stack: Stack, tokens: dict[str, str], segment: dict
) -> None:
    limit = stack.settings.max_upload_bytes
    big = b"\0" * (limit + 1)
    before = _stored(stack)
    r = upload(client, tokens["mover"], segment["id"], big, filename="big.pcd")
    assert r.status_code == 413 and "too large" in r.json()["detail"], r.text
    assert str(limit) in r.json()["detail"]

    # Chunked, without Content-Length: the limit is enforced as the bytes arrive.
    boundary = "tw-chunked"

    def body() -> Iterator[bytes]:
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
            f'filename="big.pcd"\r\n\r\n'
        ).encode()
        for _ in range(limit // (1 << 20) + 2):
            yield b"\1" * (1 << 20)
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post(
        f"/api/v1/segments/{segment['id']}/scans",
        headers={
            **auth(tokens["mover"]),
            "Content-Type": f"multipart/form-data; boundary={boundary}",
        },
        content=body(),
    )
    assert r.status_code == 413 and "too large" in r.json()["detail"], r.text
    assert stack.count(Scan, Scan.segment_id == segment["id"]) == 0
    assert _stored(stack) == before


def test_good_upload_records_hash_counts_bounds_and_metadata(
    client: TestClient, stack: Stack, tokens: dict[str, str], segment: dict
) -> None:
    content = cloud_bytes(SMALL)
    sensor = {"model": "prototype 2D LiDAR", "pulse_rate_hz": 43200}
    r = upload(
        client,
        tokens["mover"],
        segment["id"],
        content,
        filename="run7.pcd",
        kind="reference",
        extra={
            "mover_run_id": "run-7",
            "captured_at": "2024-05-01T10:20:30Z",
            "sensor": json.dumps(sensor),
        },
    )
    assert r.status_code == 201, r.text
    scan = r.json()
    assert scan["sha256"] == hashlib.sha256(content).hexdigest()
    assert scan["point_count"] == len(SMALL) == scan["finite_point_count"]
    lo, hi = SMALL.points.min(axis=0), SMALL.points.max(axis=0)
    assert scan["bbox_min"] == pytest.approx(lo.tolist(), abs=1e-6)
    assert scan["bbox_max"] == pytest.approx(hi.tolist(), abs=1e-6)
    assert scan["sensor"] == sensor and scan["mover_run_id"] == "run-7"
    assert scan["captured_at"].startswith("2024-05-01T10:20:30")
    assert scan["is_reference"] and scan["became_reference"] and not scan["comparison_queued"]
    # Content-addressed, atomically moved in: the stored file is byte-identical.
    stored = LocalStorage(stack.data_dir).absolute(
        f"scans/{scan['sha256'][:2]}/{scan['sha256']}.pcd"
    )
    assert stored.read_bytes() == content
    op = auth(tokens["operator"])
    assert client.get(f"/api/v1/scans/{scan['id']}/file", headers=op).content == content
    seg = client.get(f"/api/v1/segments/{segment['id']}", headers=op).json()
    assert seg["reference_scan_id"] == scan["id"]

    # The same file again is recognised, not stored twice.
    again = upload(client, tokens["mover"], segment["id"], content, filename="again.pcd")
    assert (
        again.status_code == 200 and again.json()["duplicate"] and again.json()["id"] == scan["id"]
    )
    assert stack.count(Scan, Scan.segment_id == segment["id"]) == 1


def test_comparison_upload_queues_a_comparison_and_kind_auto_follows_the_reference(
    client: TestClient, stack: Stack, tokens: dict[str, str], segment: dict, tmp_path: Path
) -> None:
    mover = tokens["mover"]
    cmp_bytes = cloud_bytes(tube_scan(seed=22, length_m=1.0), ".ply", tmp_path)
    early = upload(client, mover, segment["id"], cmp_bytes, filename="c.ply", kind="comparison")
    assert early.status_code == 201 and not early.json()["comparison_queued"]
    assert "no reference scan yet" in early.json()["note"]
    ref = upload(client, mover, segment["id"], cloud_bytes(SMALL), filename="r.pcd", kind=None)
    assert ref.status_code == 201 and ref.json()["kind"] == "reference"  # auto: first is reference
    later = upload(
        client, mover, segment["id"], cloud_bytes(tube_scan(seed=23, length_m=1.0)), kind=None
    )
    body = later.json()
    assert later.status_code == 201 and body["kind"] == "comparison", later.text
    assert body["comparison_queued"] and body["comparison"]["status"] == "queued"
    assert body["comparison"]["scan_id"] == body["id"]
    assert body["comparison"]["reference_scan_id"] == ref.json()["id"]
    assert stack.count(Comparison, Comparison.segment_id == segment["id"]) == 1
    history = client.get(
        f"/api/v1/segments/{segment['id']}/scans", headers=auth(tokens["operator"])
    )
    assert [s["kind"] for s in history.json()["data"]] == ["comparison", "reference", "comparison"]


def test_comparison_requests_are_checked(
    client: TestClient, tokens: dict[str, str], segment: dict
) -> None:
    op = auth(tokens["operator"])
    url = f"/api/v1/segments/{segment['id']}/comparisons"
    scan = upload(client, tokens["mover"], segment["id"], cloud_bytes(SMALL), kind="comparison")
    sid = scan.json()["id"]
    r = client.post(url, headers=op, json={"scan_id": sid, "threshold_m": 0.02})
    assert r.status_code == 409 and "no reference scan" in r.json()["detail"]
    upload(client, tokens["mover"], segment["id"], cloud_bytes(tube_scan(seed=3, length_m=1.0)))
    assert client.post(url, headers=op, json={"scan_id": sid, "threshold_m": -1}).status_code == 422
    bad = client.post(url, headers=op, json={"scan_id": sid, "params": {"detection": {"bogus": 1}}})
    # The core's other parameters are the server's: naming one is refused, and says where.
    assert bad.status_code == 422 and "params.detection" in bad.json()["detail"]
    other = make_segment(client, tokens["admin"])
    r = client.post(
        f"/api/v1/segments/{other['id']}/comparisons", headers=op, json={"scan_id": sid}
    )
    assert r.status_code in (409, 422)
    ok = client.post(url, headers=op, json={"scan_id": sid, "threshold_m": 0.05})
    assert ok.status_code == 202, ok.text
    body = ok.json()
    assert body["status"] == "queued" and body["threshold_m"] == 0.05
    assert body["params"]["detection"]["threshold_m"] == 0.05  # the stored, reproducible params


@pytest.mark.parametrize(
    ("name", "points", "finite"),
    [("bunny.pcd", 397, 397), ("car6.pcd", 10031, 10031), ("office1.pcd", 307200, 254456)],
)
def test_real_pcd_files_upload_with_their_true_counts(
    client: TestClient,
    tokens: dict[str, str],
    segment: dict,
    shared_data: Path,
    name: str,
    points: int,
    finite: int,
) -> None:
    content = (shared_data / "real-pcd" / name).read_bytes()
    r = upload(client, tokens["mover"], segment["id"], content, filename=name)
    assert r.status_code == 201, r.text
    assert (r.json()["point_count"], r.json()["finite_point_count"]) == (points, finite)
    assert r.json()["sha256"] == hashlib.sha256(content).hexdigest()
    if name == "bunny.pcd":  # the README's bounding box
        assert r.json()["bbox_min"] == pytest.approx([-0.094, 0.037, -0.055], abs=1e-3)
        assert r.json()["bbox_max"] == pytest.approx([0.060, 0.184, 0.058], abs=1e-3)
