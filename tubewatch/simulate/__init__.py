"""A 2D-LiDAR-on-a-mover simulator with known truth (scenes, sensor, mover, pairs).

``simulate_run`` ray-casts one run through a scene of boxes and polygonal cylinders and emits
what a real mover would: ScanLine objects and Odometry (with encoder and mount errors), plus the
truth. ``simulate_pair`` simulates a reference and a comparison run (scene changes applied),
assembles both with :func:`tubewatch.scan.assemble.assemble` and describes every change, the mover
errors and the true comparison -> reference mapping in a JSON-ready ``truth`` dict.
"""

from tubewatch.simulate.mover import MoverParams, TrueTrajectory
from tubewatch.simulate.pair import (
    PairFiles,
    SimulatedPair,
    SimulationParams,
    simulate_pair,
    write_pair,
)
from tubewatch.simulate.scenes import (
    Change,
    Part,
    PillarSpec,
    SceneParams,
    apply_changes,
    scene_parts,
)
from tubewatch.simulate.sensor import DEFAULT_MOUNT, SensorParams, SimulatedRun, simulate_run

__all__ = [
    "DEFAULT_MOUNT",
    "Change",
    "MoverParams",
    "PairFiles",
    "Part",
    "PillarSpec",
    "SceneParams",
    "SensorParams",
    "SimulatedPair",
    "SimulatedRun",
    "SimulationParams",
    "TrueTrajectory",
    "apply_changes",
    "scene_parts",
    "simulate_pair",
    "simulate_run",
    "write_pair",
]
