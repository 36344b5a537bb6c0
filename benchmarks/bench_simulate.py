"""Speed of the simulator and of assembly on the paper's corridor (15 m, 0.3 m/s, 20 Hz, 180 deg).

Run: ``python -m benchmarks.bench_simulate``. Prints one JSON object: simulated points per second
(median of 3 runs of ``simulate_run``), assembly seconds and points per second (median of 3), and
the point count, which should be about 1.8 million.
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Any

from tubewatch.scan.assemble import assemble
from tubewatch.simulate import MoverParams, SceneParams, SensorParams, simulate_run

REPEATS = 3


def run() -> dict[str, Any]:
    """Time simulation and assembly of the default corridor; returns the figures."""
    scene, sensor, mover = SceneParams(), SensorParams(), MoverParams()
    sim_s: list[float] = []
    asm_s: list[float] = []
    n_beams = n_points = 0
    for seed in range(REPEATS):
        t0 = time.perf_counter()
        result = simulate_run(scene, sensor, mover, seed)
        t1 = time.perf_counter()
        cloud = assemble(result.lines, result.odometry, sensor.assemble_params())
        t2 = time.perf_counter()
        sim_s.append(t1 - t0)
        asm_s.append(t2 - t1)
        n_beams = sum(len(line.ranges_m) for line in result.lines)
        n_points = len(cloud)
    sim, asm = statistics.median(sim_s), statistics.median(asm_s)
    return {
        "benchmark": "simulate",
        "scene": "corridor 15 m, 0.3 m/s, 20 Hz, 180 deg",
        "beams": n_beams,
        "points": n_points,
        "simulate_s_median": round(sim, 3),
        "simulated_points_per_s": round(n_beams / sim),
        "assemble_s_median": round(asm, 3),
        "assembled_points_per_s": round(n_points / asm),
        "simulate_s_all": [round(s, 3) for s in sim_s],
        "assemble_s_all": [round(s, 3) for s in asm_s],
    }


def main() -> None:
    print(json.dumps(run(), indent=2))


if __name__ == "__main__":
    main()
