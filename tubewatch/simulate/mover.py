"""The rail mover: its true motion, and the odometry it reports with the errors of a real one.

True motion (scene frame): the body origin stands at ``start_m`` until the first scan line, then
runs along x at ``speed_mps``, optionally with a sinusoidal speed ripple; it is level unless
``attitude_wobble_deg`` rocks it in roll and pitch.

Reported chainage (wheel encoder), for a run starting at scene x = start_m:
    reported = scene.chainage_m + start_m + start_offset_m + (1 + encoder_scale_error) * travelled
which is the usual ``(1 + scale) * true + offset`` for a run that starts at chainage 0.
Mount errors turn the real scan plane about the body's axes through the sensor (yaw about the
vertical, pitch about y, roll about x); assembly knows only the nominal mount, so the cloud is
sheared by them (x shifted in proportion to y by yaw, to z by pitch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field

from tubewatch.scan.assemble import rpy_to_matrix
from tubewatch.scan.types import Odometry


class MoverParams(BaseModel, frozen=True):
    """One run of the mover. Defaults: an error-free run over the whole scene at 0.3 m/s."""

    speed_mps: float = Field(0.3, gt=0.0, le=10.0)
    """The paper's runs: 0.3, 0.5, 1.0, 1.7 m/s."""
    start_m: float = 0.0
    """Scene x of the body at the first scan line."""
    end_m: float | None = None
    """Scene x where scanning stops; None: the scene's length."""
    start_time_s: float = 0.0
    """Time of the first scan line (e.g. 1.7e9 for Unix-like stamps)."""
    odometry_rate_hz: float = Field(100.0, gt=0.0)
    encoder_scale_error: float = Field(0.0, gt=-0.5, lt=0.5)
    """Fraction: 0.002 reports 1.002 m per true metre."""
    start_offset_m: float = 0.0
    """Error of the reported start chainage."""
    mount_yaw_error_deg: float = Field(0.0, ge=-10.0, le=10.0)
    """Real mount = nominal mount turned about the body's vertical through the sensor."""
    mount_pitch_error_deg: float = Field(0.0, ge=-10.0, le=10.0)
    """... and about the body's y (across) through the sensor: the scan plane leans fore/aft."""
    mount_roll_error_deg: float = Field(0.0, ge=-10.0, le=10.0)
    """... and about the body's x (along the tube): the scan turns within its plane."""
    speed_ripple_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    speed_ripple_period_s: float = Field(2.0, gt=0.0)
    attitude_wobble_deg: float = Field(0.0, ge=0.0, le=10.0)
    """Amplitude of a slow roll and pitch of the body (rail not level)."""
    attitude_wobble_period_s: float = Field(3.0, gt=0.0)
    imu: bool = False
    """Report the attitude (a perfect IMU) in the odometry; False leaves attitude_wxyz None."""


def rpy_to_wxyz(
    roll_rad: NDArray[np.float64], pitch_rad: NDArray[np.float64], yaw_rad: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(N, 4) unit quaternions of R = Rz(yaw) Ry(pitch) Rx(roll), each angle (N,)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )


@dataclass(frozen=True, eq=False)
class TrueTrajectory:
    """The mover's true motion and mount: what assembly should have used (for evaluation).

    T_body_sensor_true / _nominal: (4, 4); the nominal one is what the mover reports.
    """

    mover: MoverParams
    scene_chainage_m: float
    end_m: float
    T_body_sensor_true: NDArray[np.float64]
    T_body_sensor_nominal: NDArray[np.float64]
    wobble_phase_rad: tuple[float, float]

    @property
    def duration_s(self) -> float:
        """Nominal time to run from start_m to end_m."""
        return abs(self.end_m - self.mover.start_m) / self.mover.speed_mps

    @property
    def direction(self) -> float:
        """+1 running towards +x, -1 backwards."""
        return 1.0 if self.end_m >= self.mover.start_m else -1.0

    def travelled_m(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,) true distance travelled since the first scan line at times t_s (N,)."""
        m = self.mover
        # The mover stands at start_m until the first scan line, then runs.
        tau = np.maximum(np.asarray(t_s, dtype=np.float64) - m.start_time_s, 0.0)
        s = m.speed_mps * tau
        if m.speed_ripple_fraction:
            # v(t) = v (1 + a sin(2 pi t / P)) integrated: the ripple's mean is zero.
            w = 2 * math.pi / m.speed_ripple_period_s
            s = s + m.speed_mps * m.speed_ripple_fraction / w * (1.0 - np.cos(w * tau))
        return np.asarray(s, dtype=np.float64)

    def position_m(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,) true scene x of the body origin."""
        return self.mover.start_m + self.direction * self.travelled_m(t_s)

    def chainage_m(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,) true tube chainage of the body origin."""
        return self.scene_chainage_m + self.position_m(t_s)

    def reported_chainage_m(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,) what the encoder reports, errors included."""
        m = self.mover
        start = self.scene_chainage_m + m.start_m + m.start_offset_m
        return start + self.direction * (1.0 + m.encoder_scale_error) * self.travelled_m(t_s)

    def attitude_rpy_rad(
        self, t_s: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(roll, pitch), each (N,), of the body at t_s; yaw stays 0 on the rail."""
        m = self.mover
        tau = np.asarray(t_s, dtype=np.float64) - m.start_time_s
        amp = math.radians(m.attitude_wobble_deg)
        w = 2 * math.pi / m.attitude_wobble_period_s
        roll = amp * np.sin(w * tau + self.wobble_phase_rad[0])
        # Pitch at a slightly different period so that the two do not move in lock-step.
        pitch = amp * np.sin(0.77 * w * tau + self.wobble_phase_rad[1])
        return roll, pitch

    def attitude_wxyz(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 4) true body -> tube quaternions."""
        roll, pitch = self.attitude_rpy_rad(t_s)
        return rpy_to_wxyz(roll, pitch, np.zeros_like(roll))


def make_trajectory(
    mover: MoverParams,
    scene_chainage_m: float,
    scene_length_m: float,
    T_body_sensor_nominal: NDArray[np.float64],
    rng: np.random.Generator,
) -> TrueTrajectory:
    """The true trajectory of a run; the true mount adds the mover's mount errors (roll, pitch,
    yaw about the body's axes through the sensor)."""
    end = scene_length_m if mover.end_m is None else mover.end_m
    if end == mover.start_m:
        raise ValueError(f"mover start_m and end_m are both {end}: the run has no length")
    T_true = T_body_sensor_nominal.copy()
    error = rpy_to_matrix(
        math.radians(mover.mount_roll_error_deg),
        math.radians(mover.mount_pitch_error_deg),
        math.radians(mover.mount_yaw_error_deg),
    )
    T_true[:3, :3] = error @ T_body_sensor_nominal[:3, :3]
    phases = rng.uniform(0.0, 2 * math.pi, size=2)
    return TrueTrajectory(
        mover=mover,
        scene_chainage_m=scene_chainage_m,
        end_m=float(end),
        T_body_sensor_true=T_true,
        T_body_sensor_nominal=T_body_sensor_nominal.copy(),
        wobble_phase_rad=(float(phases[0]), float(phases[1])),
    )


def make_odometry(trajectory: TrueTrajectory, t_first_s: float, t_last_s: float) -> Odometry:
    """Odometry samples at the mover's rate covering [t_first_s, t_last_s] with a sample to spare
    at each end, on a grid through the first scan line's time."""
    m = trajectory.mover
    dt = 1.0 / m.odometry_rate_hz
    k0 = math.floor((t_first_s - m.start_time_s) / dt) - 1
    k1 = math.ceil((t_last_s - m.start_time_s) / dt) + 1
    ts = np.asarray(m.start_time_s + np.arange(k0, k1 + 1) * dt, dtype=np.float64)
    attitude = trajectory.attitude_wxyz(ts) if m.imu else None
    return Odometry(ts, trajectory.reported_chainage_m(ts), attitude)
