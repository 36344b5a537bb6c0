"""The decision artefact: what the change decision rested on, point by point, for the pictures.

Beside the viewer artefact (same points, same order): for each point of the reference and of
the aligned comparison, whether it was *changed* (in space the other scan saw empty, beyond the
level of detection, persisting under the along-track tolerance) and the tolerance it was held to
(``lod_m``: the larger of the threshold and M3C2's LoD95 there). The worker writes it, the
reports read it; this module is its one definition.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class DecisionArtefact:
    """reference_changed (N,) bool, comparison_changed (M,) bool; reference_lod_m (N,),
    comparison_lod_m (M,) float32 metres."""

    reference_changed: NDArray[np.bool_]
    comparison_changed: NDArray[np.bool_]
    reference_lod_m: NDArray[np.float32]
    comparison_lod_m: NDArray[np.float32]

    def __post_init__(self) -> None:
        for name, dtype in (
            ("reference_changed", np.bool_),
            ("comparison_changed", np.bool_),
            ("reference_lod_m", np.float32),
            ("comparison_lod_m", np.float32),
        ):
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.ndim != 1:
                raise ValueError(f"decision artefact: {name} must be (N,), got {value.shape}")
            object.__setattr__(self, name, value)
        if len(self.reference_changed) != len(self.reference_lod_m):
            raise ValueError("decision artefact: the reference's arrays differ in length")
        if len(self.comparison_changed) != len(self.comparison_lod_m):
            raise ValueError("decision artefact: the comparison's arrays differ in length")

    def write(self, path: Path) -> None:
        with path.open("wb") as f:
            np.savez(f, **{name: getattr(self, name) for name in DECISION_KEYS})

    @classmethod
    def read(cls, source: Path | bytes) -> DecisionArtefact:
        handle = io.BytesIO(source) if isinstance(source, bytes) else source
        with np.load(handle, allow_pickle=False) as npz:
            missing = [name for name in DECISION_KEYS if name not in npz.files]
            if missing:
                raise ValueError(f"not a decision artefact: it lacks {', '.join(missing)}")
            return cls(**{name: npz[name] for name in DECISION_KEYS})


DECISION_KEYS: Final = tuple(f.name for f in fields(DecisionArtefact))
