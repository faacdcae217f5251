"""The input side of the rigid steppers' Python API, shared by the C wrapper and the CasADi stepper
(docs/contract.md section 3.10): arrays checked for shape and finiteness, attitudes from rotation
matrices or unit quaternions, and the orthogonality diagnostic. The generated Python module has
the same functions of its own (``vigen/backends/python/rigid.py``, pasted: it runs without vigen);
``hat`` and ``matrix_to_quat`` are the reference's (:mod:`vigen.reference_rigid`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .reference_rigid import hat, matrix_to_quat

Array = NDArray[np.float64]

QUATERNION_TOLERANCE = 1e-6
"""How far from 1 the norm of an input quaternion may be (it is normalized)."""
ROTATION_TOLERANCE = 1e-10
"""Largest ``|R^T R - I|`` of an input rotation matrix."""


class RigidInputs:
    """Mixin of a rigid stepper with ``NAME``, ``AGENTS``, ``DIM`` and ``MOM``."""

    NAME: str
    AGENTS: int
    DIM: int
    MOM: int

    def _array(self, x: ArrayLike, shape: tuple[int, ...], what: str) -> Array:
        """``x`` as a contiguous float64 array of ``shape`` (ValueError: another size, not finite)."""
        a = np.array(x, dtype=np.float64)
        if a.shape != tuple(shape) and not (shape[-1:] == (1,) and a.shape == tuple(shape[:-1])):
            raise ValueError(f"{self.NAME}: {what} has shape {a.shape}; expected {tuple(shape)}")
        a = np.ascontiguousarray(a.reshape(shape))
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.NAME}: {what} is not finite")
        return a

    def hat(self, x: ArrayLike) -> Array:
        """``hat(x) y = x cross y``: ``(..., 3) -> (..., 3, 3)``."""
        return hat(x)

    def quat_to_matrix(self, quat: ArrayLike) -> Array:
        """Rotation matrices of quaternions ``[w, x, y, z]`` (normalized first; a norm off 1 by more
        than 1e-6 is a ValueError): ``R = (w^2 - |u|^2) I + 2 u u^T + 2 w hat(u)``."""
        qa = np.asarray(quat, dtype=np.float64)
        if qa.shape[-1:] != (4,):
            raise ValueError(f"{self.NAME}: quaternions have 4 components, got shape {qa.shape}")
        norm = np.linalg.norm(qa, axis=-1, keepdims=True)
        if not np.all(np.abs(norm - 1.0) <= QUATERNION_TOLERANCE):
            raise ValueError(f"{self.NAME}: quaternions must have unit norm (within 1e-6)")
        qa = qa / norm
        w, u = qa[..., 0], qa[..., 1:]
        uu = u[..., :, None] * u[..., None, :]
        out = ((w * w - np.sum(u * u, axis=-1))[..., None, None] * np.eye(3) + 2.0 * uu
               + 2.0 * w[..., None, None] * hat(u))
        return np.asarray(out, dtype=np.float64)

    def matrix_to_quat(self, R: ArrayLike) -> Array:
        """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of rotation matrices (Shepperd's pivot):
        ``(..., 3, 3) -> (..., 4)`` (:func:`vigen.reference_rigid.matrix_to_quat`)."""
        return matrix_to_quat(R)

    def _attitudes(self, attitudes: ArrayLike | None) -> Array:
        """Attitudes as the steppers keep them: 3-D matrices (AGENTS, 3, 3) from matrices or
        quaternions (AGENTS, 4); 2-D angles (AGENTS, 1). None: the identity."""
        s = self.AGENTS
        if attitudes is None:
            return np.tile(np.eye(3), (s, 1, 1)) if self.DIM == 3 else np.zeros((s, 1))
        a = np.asarray(attitudes, dtype=np.float64)
        if self.DIM == 2:
            return self._array(a, (s, 1), "attitudes (one angle per agent)")
        if a.shape == (s, 4):
            return np.ascontiguousarray(self.quat_to_matrix(self._array(a, (s, 4), "attitudes (quaternions)")))
        return self._rotations(self._array(a, (s, 3, 3), "attitudes (rotation matrices or quaternions)"))

    def _rotations(self, R: Array) -> Array:
        """``R`` when every attitude is a rotation (``|R^T R - I| <= 1e-10``, det > 0), else ValueError."""
        err = np.max(np.abs(np.einsum("sba,sbc->sac", R, R) - np.eye(3)))
        if not err <= ROTATION_TOLERANCE or not np.all(np.linalg.det(R) > 0):
            raise ValueError(f"{self.NAME}: attitudes are not rotation matrices (|R^T R - I| = {err:.1e}); expected "
                             "orthogonal matrices with determinant 1, or unit quaternions [w, x, y, z]")
        return R

    def orthogonality_error(self, R: ArrayLike) -> float:
        """``max |R^T R - I|`` over the agents (and states): how far attitudes are off SO(3); 0 in
        2-D, where attitudes are angles."""
        if self.DIM == 2:
            return 0.0
        Ra = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
        return float(np.max(np.abs(np.einsum("sba,sbc->sac", Ra, Ra) - np.eye(3))))

    def _steps(self, steps: object) -> int:
        """A step count: an integer in 0 .. 2^31 - 1 (TypeError for a float, a bool or a string)."""
        if isinstance(steps, (bool, np.bool_)) or not isinstance(steps, (int, np.integer)):
            raise TypeError(f"{self.NAME}: steps must be an integer, got {steps!r}")
        n = int(steps)
        if not 0 <= n < 2**31:
            raise ValueError(f"{self.NAME}: steps must be in 0 .. 2^31 - 1, got {n}")
        return n
