"""The scanner's geometry: where a 2D LiDAR's rays start in the cross-section, and how it turns.

The mover carries the scanner along the tube (x); every ray of a rotation lies in the
cross-section plane and starts on the scanner's rotation axis, a line along x through
``axis_yz_m`` (y across, z up, metres, segment frame). Change detection's free-space test needs
that axis: a ray from the wrong place "passes" surfaces that the real one stopped at.

The geometry is data that comes with a scan, never a default:

* ``given``: a mover record, a stream's run header or a bag's TF state the mount
  (:class:`SensorSpec`, the ``sensor`` object of the API and of ``tubewatch compare --mover``);
* ``viewpoint``: a PCD file's VIEWPOINT that is not the identity (PCL's default);
* ``estimated``: worked out from the points (:mod:`tubewatch.scan.axis_estimate`), with its
  uncertainty; an uncertain axis widens the free-space test.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tubewatch.scan.assemble import MountParams
from tubewatch.scan.types import RigidMatrix4

GeometrySource = Literal["given", "viewpoint", "estimated"]

_AXIS_LIMIT_M = 50.0
"""No tube is wider: an axis beyond this is a unit error (millimetres for metres)."""


class SensorSpec(BaseModel):
    """The scanner as a user states it (a mover's calibration): the ``sensor`` object.

    ``axis_yz_m`` is the rotation axis in the cross-section of the tube frame with the mover
    level on its rail: the mount's translation (y, z) relative to the point the encoder's
    chainage refers to. Given ``T_body_sensor`` (4x4, sensor -> mover body) instead, the axis
    is its translation's (y, z); given both, they must agree to 1 mm.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    axis_yz_m: tuple[float, float] | None = None
    fov_deg: float | None = Field(None, gt=0.0, le=360.0)
    rotation_hz: float | None = Field(None, gt=0.0, le=1000.0)
    pulse_rate_hz: float | None = Field(None, gt=0.0, le=1e8)
    range_sigma_m: float | None = Field(None, ge=0.0, le=1.0)
    T_body_sensor: RigidMatrix4 | None = None

    @model_validator(mode="after")
    def _axis(self) -> SensorSpec:
        if self.axis_yz_m is not None:
            y, z = self.axis_yz_m
            if not (math.isfinite(y) and math.isfinite(z)):
                raise ValueError("sensor axis_yz_m must be finite")
            if max(abs(y), abs(z)) > _AXIS_LIMIT_M:
                raise ValueError(
                    f"sensor axis_yz_m {self.axis_yz_m} lies beyond {_AXIS_LIMIT_M:g} m: "
                    "metres are expected"
                )
        if self.T_body_sensor is not None:
            # The field's type has checked that the matrix is rigid.
            t = MountParams(matrix=self.T_body_sensor).as_matrix()[:3, 3]
            if self.axis_yz_m is None:
                object.__setattr__(self, "axis_yz_m", (float(t[1]), float(t[2])))
            elif np.hypot(t[1] - self.axis_yz_m[0], t[2] - self.axis_yz_m[1]) > 1e-3:
                raise ValueError(
                    f"sensor axis_yz_m {self.axis_yz_m} disagrees with T_body_sensor's "
                    f"translation ({t[1]:.4f}, {t[2]:.4f})"
                )
        if self.axis_yz_m is None:
            raise ValueError("sensor needs axis_yz_m (or T_body_sensor)")
        return self


class ScannerGeometry(BaseModel):
    """The geometry a comparison used for one scan, stored with its result.

    axis_yz_m: the rotation axis (y, z), metres, in the frame of the scan's own points.
    axis_sigma_m: one standard deviation of the axis position (0 for a calibrated mount).
    source: where it came from (see the module docstring).
    angle_increment_deg: between consecutive beams, when known or estimated.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    axis_yz_m: tuple[float, float]
    axis_sigma_m: float = Field(0.0, ge=0.0)
    source: GeometrySource
    fov_deg: float | None = None
    rotation_hz: float | None = None
    pulse_rate_hz: float | None = None
    range_sigma_m: float | None = None
    angle_increment_deg: float | None = None
    notes: tuple[str, ...] = ()

    @classmethod
    def from_spec(cls, spec: SensorSpec) -> ScannerGeometry:
        """A user's statement of the mount: source ``given``, no uncertainty."""
        assert spec.axis_yz_m is not None  # the validator guarantees it
        increment = None
        if spec.rotation_hz and spec.pulse_rate_hz:
            increment = 360.0 * spec.rotation_hz / spec.pulse_rate_hz
        return cls(
            axis_yz_m=spec.axis_yz_m,
            source="given",
            fov_deg=spec.fov_deg,
            rotation_hz=spec.rotation_hz,
            pulse_rate_hz=spec.pulse_rate_hz,
            range_sigma_m=spec.range_sigma_m,
            angle_increment_deg=increment,
        )

    @classmethod
    def from_viewpoint(cls, viewpoint: NDArray[np.float64] | None) -> ScannerGeometry | None:
        """A PCD VIEWPOINT (tx ty tz qw qx qy qz, the cloud's local frame) that places the
        scanner; None for the identity, PCL's "unknown"."""
        if viewpoint is None:
            return None
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(7)
        if np.allclose(vp, [0, 0, 0, 1, 0, 0, 0]):
            return None
        return cls(
            axis_yz_m=(float(vp[1]), float(vp[2])),
            source="viewpoint",
            notes=("axis from the file's VIEWPOINT",),
        )

    def mapped(self, T: NDArray[np.float64], x_m: float) -> ScannerGeometry:
        """The axis seen through T (4, 4), which maps this scan's points into another frame,
        taken at the scan's x_m (T's rotation is small: the axis stays nearly along x)."""
        p = np.asarray(T, dtype=np.float64) @ np.array([x_m, *self.axis_yz_m, 1.0])
        return self.model_copy(update={"axis_yz_m": (float(p[1]), float(p[2]))})

    def viewpoint(self) -> NDArray[np.float64]:
        """(7,) the PCD VIEWPOINT that records this axis (x 0, no rotation)."""
        return np.array([0.0, self.axis_yz_m[0], self.axis_yz_m[1], 1.0, 0.0, 0.0, 0.0])
