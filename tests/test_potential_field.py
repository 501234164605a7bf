"""The potential field's forces and escape (§2, §3.4-3.5)."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.planner.barriers import OcclusionConstraint
from vsplan.planner.camera import Camera
from vsplan.planner.parameterization import upsilon_from_pose
from vsplan.planner.pipeline import plan
from vsplan.planner.potential_field import Field, FieldSettings

from conftest import load_scene, request_of, truth_of


def _field(name: str):
    tr = truth_of(load_scene(name))
    cam = Camera.from_dict(tr.scene["camera"])
    occ = tuple(
        OcclusionConstraint(o["point"], tuple(o["polygon"]), o["min_distance"])
        for o in tr.scene["occlusions"]
    )
    P = tr.X / tr.d_star
    ups0 = upsilon_from_pose(tr.R, tr.t_scaled)
    px0, _ = cam.project((P - ups0[:3]) @ tr.R)
    pxg, _ = cam.project(P)
    return Field(cam, P, FieldSettings(occlusions=occ), px0, pxg), ups0


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-003"])
def test_centered_attraction_is_the_modified_force_of_eq6(name):
    """F = -(∂f/∂Υ)^-1 (f - f*) for f = (x_g, y_g, log ρ_g, uθ): check ∂f/∂Υ by finite
    differences of f, and that F moves f straight toward f*."""
    fld, ups0 = _field(name)
    rng = np.random.default_rng(0)
    for lam in (1.0, 0.6, 0.3):
        ups = lam * ups0 + rng.normal(size=6) * 0.01
        F = fld.centered_attraction(ups)
        h = 1e-7
        J = np.column_stack(
            [
                (fld._centered_features(ups + h * e) - fld._centered_features(ups - h * e))
                / (2 * h)
                for e in np.eye(6)
            ]
        )
        err = fld._centered_features(ups) - fld.f_goal
        np.testing.assert_allclose(J @ F, -err, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-003"])
def test_the_centroid_rows_of_the_centered_jacobian_are_the_kernels_point_jacobian(name):
    """The field writes the centroid's point interaction matrix out (normalized
    coordinates); the kernel's ``∂s/∂Υ = L M`` in pixels (``feature_jacobian``) is its
    oracle: ``a^-1`` times the kernel's rows of the centroid's image equals them."""
    from vsplan.planner.camera import to_camera_frame
    from vsplan.planner.interaction_matrix import feature_jacobian
    from vsplan.planner.parameterization import rotation_from_utheta

    fld, ups0 = _field(name)
    cam = fld.cam
    rng = np.random.default_rng(1)
    for lam in (1.0, 0.5, 0.0):
        ups = lam * ups0 + rng.normal(size=6) * 0.01
        J, _ = fld.centered_jacobian(ups)
        R = rotation_from_utheta(ups[3:])
        gc = to_camera_frame(fld.centroid[None, :], R, ups[:3])
        px, z = cam.project(gc)
        kernel = np.linalg.solve(cam.a, feature_jacobian(cam, px, z, ups))
        np.testing.assert_allclose(J[:2], kernel, rtol=1e-10, atol=1e-12)


def test_regression_escape_no_longer_ping_pongs():
    """mixed-1-001 with initial and desired swapped: the field went back to the Cartesian
    attraction as soon as the straight segment was feasible, although it crossed a barrier
    zone, and stalled again -- 6 escapes and a camera path 7x the straight line.  It now goes
    back only when the segment is clear of every zone."""
    scene = load_scene("mixed-1-001")
    req = request_of(scene, initial=scene["desired"], desired=scene["initial"])
    p = plan(req)
    assert p.diagnostics.escapes <= 2
    c = p.camera_path[:, :3]
    ratio = np.linalg.norm(np.diff(c, axis=0), axis=1).sum() / np.linalg.norm(c[0])
    assert ratio < 3.0
