"""Image trajectories (§3.3): the projection of the scaled marks equals eqs. 13-15."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplan.planner.camera import Camera
from vsplan.planner.image_trajectories import image_features, image_trajectories

from conftest import SCENE_NAMES, load_scene, truth_of


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_projection_of_scaled_marks_equals_the_homography_form(name):
    """μ p_jk = G_k p*_j + (d_j/Z*_j) A R_k^T t_k/d* (eqs. 13-15), from the truth."""
    tr = truth_of(load_scene(name))
    cam = Camera.from_dict(tr.scene["camera"])
    A = tr.K
    Ainv = np.linalg.inv(A)
    P = tr.X / tr.d_star
    p_star = np.column_stack([np.array(tr.scene["desired"]), np.ones(len(P))])
    kappa = tr.parallax
    rng = np.random.default_rng(0)
    ups_i = np.concatenate([tr.t_scaled, Rotation.from_matrix(tr.R).as_rotvec()])
    for lam in rng.uniform(0, 1, 5):
        ups = lam * ups_i + rng.normal(size=6) * 0.02
        R = Rotation.from_rotvec(ups[3:]).as_matrix()
        td = ups[:3]
        G = A @ (R.T - R.T @ np.outer(td, tr.normal)) @ Ainv  # eq. 13
        # eq. 15 with the desired pixels recomputed exactly from the truth
        p_star_exact = (P @ A.T) / P[:, 2:3]
        mu_p = p_star_exact @ G.T + np.outer(kappa, A @ R.T @ td)
        ref = mu_p[:, :2] / mu_p[:, 2:3]
        px, rho = image_features(cam, P, ups)
        np.testing.assert_allclose(px, ref, atol=1e-8)
        # ρ = Z/d* of the true marks
        Z = ((tr.X - td * tr.d_star) @ R)[:, 2]
        np.testing.assert_allclose(rho, Z / tr.d_star, atol=1e-12)
        assert np.abs(p_star_exact[:, :2] - p_star[:, :2]).max() < 5e-3  # file precision


def test_batch_equals_single():
    tr = truth_of(load_scene("paper-like"))
    cam = Camera.from_dict(tr.scene["camera"])
    path = np.linspace(np.zeros(6), np.r_[tr.t_scaled, 0.3, 0.2, 0.1], 7)
    F, R = image_trajectories(cam, tr.X / tr.d_star, path)
    assert F.shape == (7, 11, 2) and R.shape == (7, 11)
    for k in range(7):
        px, rho = image_features(cam, tr.X / tr.d_star, path[k])
        np.testing.assert_array_equal(F[k], px)
        np.testing.assert_array_equal(R[k], rho)
