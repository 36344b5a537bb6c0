"""Stored parameters across versions: a comparison queued before an upgrade still runs."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from tubewatch.compare.pipeline import PipelineParams


def test_parameters_stored_by_this_version_come_back_unchanged() -> None:
    params = PipelineParams().with_threshold(0.015)
    back, dropped = PipelineParams.from_stored(params.model_dump(mode="json"))
    assert back == params and dropped == ()


def test_fields_an_earlier_version_stored_are_dropped_and_named() -> None:
    stored = PipelineParams().with_threshold(0.03).model_dump(mode="json")
    # ``objects.min_extent_m`` was stored with every result until it was removed (never read).
    stored["objects"]["min_extent_m"] = 0.05
    stored["retired_top_level"] = True
    back, dropped = PipelineParams.from_stored(stored)
    assert sorted(dropped) == ["objects.min_extent_m", "retired_top_level"]
    assert back.threshold_m == 0.03 and back.detection.threshold_m == 0.03
    with pytest.raises(ValidationError, match="min_extent_m"):
        PipelineParams.model_validate(stored)  # strict validation of new input is unchanged


def test_known_fields_are_still_validated_strictly() -> None:
    stored = PipelineParams().model_dump(mode="json")
    stored["objects"]["pair_distance_m"] = "far"
    with pytest.raises(ValidationError, match="pair_distance_m"):
        PipelineParams.from_stored(stored)
