"""Finite-difference checks of L (eq. 9/20), M (eq. 20), ∂s/∂Υ and the rotation helpers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplan.planner.camera import Camera
from vsplan.planner.image_trajectories import image_features
from vsplan.planner.interaction_matrix import feature_jacobian, interaction_matrix
from vsplan.planner.parameterization import (
    right_jacobian,
    right_jacobian_inverse,
    rotation_from_utheta,
    utheta_from_rotation,
    velocity_jacobian,
    velocity_jacobian_inverse,
)

from conftest import load_scene, truth_of

H = 1e-6


def _moved(R, t, twist, h):
    """Pose after moving with the camera-frame twist (v, ω) for time h (exact screw)."""
    v, w = twist[:3], twist[3:]
    return R @ Rotation.from_rotvec(w * h).as_matrix(), t + R @ (v * h)


def _rng_twist(rng):
    return rng.normal(size=6) * np.array([0.1, 0.1, 0.1, 0.3, 0.3, 0.3])


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-003", "hard-2-002"])
def test_interaction_matrix_matches_finite_differences(name):
    tr = truth_of(load_scene(name))
    cam = Camera.from_dict(tr.scene["camera"] | {"skew": 3.0})  # exercise the skew term
    tr = type(tr)(tr.scene, cam.K, tr.X, tr.R, tr.t, tr.normal, tr.d_star)
    rng = np.random.default_rng(1)
    for _ in range(5):
        twist = _rng_twist(rng)
        p0, Z = tr.project(tr.R, tr.t)
        pp, _ = tr.project(*_moved(tr.R, tr.t, twist, H))
        pm, _ = tr.project(*_moved(tr.R, tr.t, twist, -H))
        fd = ((pp - pm) / (2 * H)).ravel()
        L = interaction_matrix(cam, p0, Z / tr.d_star, d_star=tr.d_star)
        assert L.shape == (2 * len(p0), 6)
        np.testing.assert_allclose(L @ twist, fd, rtol=1e-6, atol=1e-5)


def test_velocity_jacobian_maps_upsilon_rate_to_camera_twist():
    rng = np.random.default_rng(2)
    d_star = 0.47
    for _ in range(10):
        R = Rotation.from_rotvec(rng.normal(size=3) * 0.9).as_matrix()
        t = rng.normal(size=3) * 0.3
        twist = _rng_twist(rng)

        def ups(R_, t_):
            return np.concatenate([t_ / d_star, Rotation.from_matrix(R_).as_rotvec()])

        fd = (ups(*_moved(R, t, twist, H)) - ups(*_moved(R, t, twist, -H))) / (2 * H)
        u0 = ups(R, t)
        M = velocity_jacobian(u0, d_star)
        np.testing.assert_allclose(M @ fd, twist, atol=1e-6)
        np.testing.assert_allclose(velocity_jacobian_inverse(u0, d_star) @ M, np.eye(6), atol=1e-12)


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-006"])
def test_feature_jacobian_matches_finite_differences_of_the_projection(name):
    tr = truth_of(load_scene(name))
    cam = Camera.from_dict(tr.scene["camera"])
    P = tr.X / tr.d_star
    rng = np.random.default_rng(3)
    for _ in range(5):
        ups = np.concatenate([tr.t_scaled, Rotation.from_matrix(tr.R).as_rotvec()])
        ups = ups * rng.uniform(0.2, 1.0)
        px, rho = image_features(cam, P, ups)
        J = feature_jacobian(cam, px, rho, ups)
        fd = np.empty_like(J)
        for k in range(6):
            e = np.zeros(6)
            e[k] = H
            fd[:, k] = (
                image_features(cam, P, ups + e)[0] - image_features(cam, P, ups - e)[0]
            ).ravel() / (2 * H)
        np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-3)
        # the paper's remark: L(d*) M(d*) does not depend on d*
        for d_star in (0.3, 2.0):
            LM = interaction_matrix(cam, px, rho, d_star) @ velocity_jacobian(ups, d_star)
            np.testing.assert_allclose(LM, J, atol=1e-9)


def test_rotation_round_trip_including_near_pi():
    rng = np.random.default_rng(4)
    angles = [0.0, 1e-8, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-6, np.pi - 1e-3]
    for a in angles:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        w = a * axis
        R = rotation_from_utheta(w)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        w2 = utheta_from_rotation(R)
        np.testing.assert_allclose(rotation_from_utheta(w2), R, atol=1e-9)
        if a < np.pi - 1e-4:
            np.testing.assert_allclose(w2, w, atol=1e-9)


def test_right_jacobian_inverse():
    rng = np.random.default_rng(5)
    for a in (0.0, 1e-7, 0.3, 1.5, 3.0):
        w = rng.normal(size=3)
        w *= a / max(np.linalg.norm(w), 1e-300)
        np.testing.assert_allclose(
            right_jacobian(w) @ right_jacobian_inverse(w), np.eye(3), atol=1e-9
        )
