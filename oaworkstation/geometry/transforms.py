"""Rigid and similarity transforms between named frames.

A transform named ``a_to_b`` maps point coordinates from frame a into frame b:
``p_b = a_to_b.apply(p_a)``. Composition reads right to left like matrices:
``a_to_c = b_to_c @ a_to_b``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oaworkstation.geometry.rotations import is_rotation, matrix_to_opk, opk_to_matrix


@dataclass(frozen=True)
class Transform:
    """p_b = scale * rotation @ p_a + translation (scale 1: rigid)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=float)
        t = np.asarray(self.translation, dtype=float).reshape(3)
        if not is_rotation(r, tol=1e-6):
            raise ValueError("rotation is not a proper rotation matrix")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be positive and finite, got {self.scale}")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "scale", float(self.scale))

    # construction -------------------------------------------------------
    @classmethod
    def identity(cls) -> "Transform":
        return cls()

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "Transform":
        m = np.asarray(matrix, dtype=float)
        if m.shape == (3, 4):
            m = np.vstack([m, [0, 0, 0, 1]])
        if m.shape != (4, 4):
            raise ValueError(f"expected a 4x4 or 3x4 matrix, got {m.shape}")
        a = m[:3, :3]
        scale = float(np.cbrt(np.linalg.det(a)))
        return cls(a / scale, m[:3, 3], scale)

    @classmethod
    def from_opk(cls, omega: float, phi: float, kappa: float, translation, scale: float = 1.0,
                 degrees: bool = False) -> "Transform":
        return cls(opk_to_matrix(omega, phi, kappa, degrees=degrees), translation, scale)

    # views --------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def opk(self, degrees: bool = False) -> tuple[float, float, float]:
        return matrix_to_opk(self.rotation, degrees=degrees)

    # algebra ------------------------------------------------------------
    @classmethod
    def _checked_already(cls, rotation: np.ndarray, translation: np.ndarray, scale: float) -> "Transform":
        """A transform from parts derived from valid ones (an inverse, a product): no re-validation,
        which costs more than the algebra itself on the per-ping paths."""
        out = object.__new__(cls)
        object.__setattr__(out, "rotation", rotation)
        object.__setattr__(out, "translation", translation)
        object.__setattr__(out, "scale", float(scale))
        return out

    def inverse(self) -> "Transform":
        r_inv = self.rotation.T
        return Transform._checked_already(r_inv, -(r_inv @ self.translation) / self.scale, 1.0 / self.scale)

    def __matmul__(self, other: "Transform") -> "Transform":
        """(self @ other).apply(p) == self.apply(other.apply(p))."""
        return Transform._checked_already(
            self.rotation @ other.rotation,
            self.scale * (self.rotation @ other.translation) + self.translation,
            self.scale * other.scale,
        )

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points of shape (3,) or (N, 3)."""
        p = np.asarray(points, dtype=float)
        return self.scale * (p @ self.rotation.T) + self.translation

    def apply_vector(self, vectors: np.ndarray) -> np.ndarray:
        """Map directions (rotation and scale only)."""
        return self.scale * (np.asarray(vectors, dtype=float) @ self.rotation.T)

    def to_dict(self) -> dict:
        omega, phi, kappa = self.opk(degrees=True)
        return {
            "matrix": self.matrix.tolist(),
            "omega_deg": omega, "phi_deg": phi, "kappa_deg": kappa,
            "translation_m": self.translation.tolist(), "scale": self.scale,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Transform":
        if "matrix" in data:
            return cls.from_matrix(np.asarray(data["matrix"], dtype=float))
        return cls.from_opk(data["omega_deg"], data["phi_deg"], data["kappa_deg"],
                            data["translation_m"], data.get("scale", 1.0), degrees=True)


def invert_matrix(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid or similarity matrix without a general inverse."""
    return Transform.from_matrix(matrix).inverse().matrix


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 matrix to points (3,) or (N, 3)."""
    m = np.asarray(matrix, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ m[:3, :3].T + m[:3, 3]
