"""Small simulated pairs shared by the core tests (cached: each is simulated once per session)."""

from __future__ import annotations

from functools import lru_cache

from tubewatch.simulate import (
    Change,
    MoverParams,
    Part,
    SceneParams,
    SensorParams,
    SimulatedPair,
    SimulationParams,
    simulate_pair,
)

ERRORS = MoverParams(
    speed_mps=0.5, encoder_scale_error=0.002, start_offset_m=0.03, mount_yaw_error_deg=0.3
)


@lru_cache(maxsize=16)
def corridor_pair(
    changes: tuple[Change, ...] = (),
    seed: int = 0,
    speed: float = 0.5,
    rate: float = 20.0,
    length: float = 8.0,
) -> SimulatedPair:
    """A corridor (8 m: brackets every 2.5 m, the paper's three pillars), 180 degrees."""
    return simulate_pair(
        SimulationParams(
            scene=SceneParams(kind="corridor", length_m=length),
            sensor=SensorParams(rotation_hz=rate),
            reference_mover=MoverParams(speed_mps=speed),
            comparison_mover=ERRORS.model_copy(update={"speed_mps": speed}),
            changes=changes,
            seed=seed,
        )
    )


@lru_cache(maxsize=8)
def tube_pair(changes: tuple[Change, ...] = (), seed: int = 0) -> SimulatedPair:
    """A 9 m circular tube, 3.5 m across, 360 degree scanner at 20 Hz, 1 m/s."""
    return simulate_pair(
        SimulationParams(
            scene=SceneParams(kind="tube", length_m=9.0),
            sensor=SensorParams(fov_deg=360.0),
            reference_mover=MoverParams(speed_mps=1.0),
            comparison_mover=ERRORS.model_copy(update={"speed_mps": 1.0}),
            changes=changes,
            seed=seed,
        )
    )


def box(name: str, centre: tuple[float, float, float], size: tuple[float, float, float]) -> Part:
    return Part(name=name, category="object", centre_m=centre, size_m=size)
