"""The viewer artefact: the NPZ a comparison leaves for the 3D viewer and the reports.

The worker writes it, the API's reports read it, and the viewer gets it over HTTP (by a viewer
ticket sent in ``TICKET_HEADER``); this module is the one definition of its keys, dtypes and
shapes. Coordinates are float32 in the segment's local frame (the reference scan's): absolute =
``origin`` + points.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

TICKET_HEADER: Final = "X-Viewer-Ticket"
"""The HTTP header in which the viewer hands the API the ticket of a viewer link."""


@dataclass(frozen=True, eq=False)
class ViewerArtefact:
    """One comparison as the viewer draws it.

    reference_points: (N, 3) float32, reference-local (segment) frame.
    comparison_points: (M, 3) float32, the aligned comparison, same frame.
    reference_deviation_m, comparison_deviation_m: (N,), (M,) float32, NaN without support.
    reference_labels, comparison_labels: (N,), (M,) int32 anomaly index, or -1.
    origin: (3,) float64, where the local frame's zero lies.
    T_reference_comparison: (4, 4) float64, the registration.
    chainage_start_m: the segment's start in the tube.
    """

    reference_points: NDArray[np.float32]
    comparison_points: NDArray[np.float32]
    reference_deviation_m: NDArray[np.float32]
    comparison_deviation_m: NDArray[np.float32]
    reference_labels: NDArray[np.int32]
    comparison_labels: NDArray[np.int32]
    origin: NDArray[np.float64]
    T_reference_comparison: NDArray[np.float64]
    chainage_start_m: float

    def __post_init__(self) -> None:
        def put(name: str, dtype: type, shape: tuple[int | None, ...]) -> None:
            value: NDArray[np.generic] = np.asarray(getattr(self, name), dtype=dtype)
            if value.ndim != len(shape) or any(
                want is not None and got != want
                for got, want in zip(value.shape, shape, strict=True)
            ):
                raise ValueError(f"viewer artefact: {name} has shape {value.shape}, want {shape}")
            object.__setattr__(self, name, value)

        n, m = len(self.reference_points), len(self.comparison_points)
        put("reference_points", np.float32, (n, 3))
        put("comparison_points", np.float32, (m, 3))
        put("reference_deviation_m", np.float32, (n,))
        put("comparison_deviation_m", np.float32, (m,))
        put("reference_labels", np.int32, (n,))
        put("comparison_labels", np.int32, (m,))
        put("origin", np.float64, (3,))
        put("T_reference_comparison", np.float64, (4, 4))
        object.__setattr__(self, "chainage_start_m", float(self.chainage_start_m))

    def write(self, path: Path) -> None:
        """Write the NPZ (uncompressed: the viewer loads it whole)."""
        with path.open("wb") as f:
            np.savez(f, **{name: getattr(self, name) for name in VIEWER_KEYS})

    @classmethod
    def read(cls, source: Path | bytes) -> ViewerArtefact:
        """Read an artefact from a file or from the bytes of one (the viewer's download)."""
        handle = io.BytesIO(source) if isinstance(source, bytes) else source
        with np.load(handle) as npz:
            missing = [name for name in VIEWER_KEYS if name not in npz.files]
            if missing:
                raise ValueError(f"not a viewer artefact: it lacks {', '.join(missing)}")
            values = {name: npz[name] for name in VIEWER_KEYS}
        values["chainage_start_m"] = float(values["chainage_start_m"])
        return cls(**values)


VIEWER_KEYS: Final = tuple(f.name for f in fields(ViewerArtefact))
"""The NPZ's keys, in the order above."""


def read_origin(path: Path) -> NDArray[np.float64]:
    """(3,) the artefact's ``origin`` alone (an NPZ reads one key without the others)."""
    with np.load(path) as npz:
        return np.asarray(npz["origin"], dtype=np.float64).reshape(3)
