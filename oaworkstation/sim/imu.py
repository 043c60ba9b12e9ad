"""Simulated inertial sensors: accelerometer and gyro with bias and white noise.

Default figures are a consumer MEMS IMU like the ZED2's (BMI085-class):
accelerometer noise ~ 0.0016 m/s^2/sqrt(Hz) x sqrt(rate), gyro ~ 0.014 deg/s/sqrt(Hz).
Outputs are in the sensor frame: specific force f = R^T (a - g), angular rate w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oaworkstation.geometry.rotations import quaternion_from_matrix
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.trajectory import GRAVITY_WORLD, Trajectory


@dataclass
class ImuSample:
    t: np.ndarray  # (N,) simulation time, s
    linear_acceleration: np.ndarray  # (N, 3) m/s^2, specific force in the sensor frame
    angular_velocity: np.ndarray  # (N, 3) rad/s in the sensor frame
    orientation_xyzw: np.ndarray  # (N, 4) sensor-to-world (ENU) quaternion, as a fused AHRS would give
    temperature_c: np.ndarray  # (N,)


@dataclass
class ImuModel:
    trajectory: Trajectory
    rate_hz: float = 400.0
    accel_noise_std: float = 0.03  # m/s^2 per sample at 400 Hz
    gyro_noise_std: float = 0.0049  # rad/s per sample at 400 Hz
    accel_bias_std: float = 0.02
    gyro_bias_std: float = 0.002
    temperature_c: float = 21.5
    seed: int = 0

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self.accel_bias = rng.normal(0, self.accel_bias_std, 3)
        self.gyro_bias = rng.normal(0, self.gyro_bias_std, 3)
        self._rng = np.random.default_rng(self.seed + 1)

    def sample_times(self, t0: float = 0.0, t1: float | None = None) -> np.ndarray:
        t1 = self.trajectory.duration if t1 is None else t1
        return np.arange(t0, t1, 1.0 / self.rate_hz)

    def sample(self, ts, sensor_to_body: Transform | None = None) -> ImuSample:
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        s2b = sensor_to_body or Transform.identity()
        b2w = self.trajectory.body_to_world_matrices(ts)[:, :3, :3]
        s2w = b2w @ s2b.rotation
        a_world = self.trajectory.acceleration_world(ts)
        f_world = a_world - GRAVITY_WORLD
        f = np.einsum("nji,nj->ni", s2w, f_world)
        w_body = self.trajectory.angular_velocity_body(ts)
        w = w_body @ s2b.rotation  # R^T w for each row
        n = len(ts)
        f = f + self.accel_bias + self._rng.normal(0, self.accel_noise_std, (n, 3))
        w = w + self.gyro_bias + self._rng.normal(0, self.gyro_noise_std, (n, 3))
        temp = self.temperature_c + 0.3 * np.sin(ts / 120.0) + self._rng.normal(0, 0.02, n)
        return ImuSample(ts, f, w, quaternion_from_matrix(s2w), temp)
