"""Tests of the scaled Euclidean reconstruction (paper §3.1-3.3) against the scenes' truth.

The reconstruction only ever gets pixels; the truth (``points``, ``initial_pose``) is used here
to synthesise images and to check the result.  Two kinds of exact data:

* ``exact`` images: the scene's truth made exactly consistent (rotation re-orthonormalized,
  plane marks projected onto their best-fit plane, ~5e-7 m) and projected in float64;
  everything must match to ``ATOL`` (measured error ~1e-14).
* the scene file's own ``initial``/``desired`` pixels: the file stores the points rounded to
  1e-6 m and the plane marks are coplanar only to ~5e-7 m, so the truth itself is only good to
  a few 1e-6 in scaled units; tolerance ``FILE_ATOL`` (measured error <= 9e-6).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from vsplan import scenes
from vsplan.planner import scaled_reconstruction as sr
from vsplan.planner.camera import Camera
from vsplan.planner.errors import DegenerateConfiguration, InvalidInput, ReconstructionFailed
from vsplan.planner.scaled_reconstruction import (
    Reconstruction,
    compose_homography,
    decompose_homography,
    estimate_homography,
    reconstruct,
)
from vsplan.planner.scaled_reconstruction.checks import check_plane_shape
from vsplan.planner.scaled_reconstruction.geometry import collinearities, collinearity, cross
from vsplan.planner.scaled_reconstruction.homography_route import homography_route
from vsplan.planner.scaled_reconstruction.result import residual_px
from vsplan.planner.scaled_reconstruction.routes import dispatch

NAMES = scenes.names()
ATOL = 1e-9  # exact synthetic data (measured max 3e-14)
RES_EXACT_PX = 1e-9  # measured max 4e-12 px
FILE_ATOL = 5e-5  # scene-file pixels vs rounded truth (measured max 8.6e-6)
SIGMA = 0.5  # pixel noise of the noisy tests
# Per-run bounds at 0.5 px noise: (rotation deg, t-direction deg, normal deg, |t_d| relative).
# Measured over 100 seeds x 3 routes per scene (docs/reconstruction.md): max 7.0 / 6.8 / 8.7 deg
# and 0.14 on every scene but mixed-1-005, whose short baseline (|t_d| = 0.31) with a 103 deg
# rotation leaves the translation direction and the plane poorly determined by 0.5 px noise
# (max 7.6 / 31.5 / 73 deg, |t_d| off by up to 5x; the reprojection-error optimum itself is
# that far from the truth, the solver is not at fault).
NOISY_BOUNDS = (10.0, 10.0, 12.0, 0.25)
NOISY_BOUNDS_SCENE = {"mixed-1-005": (10.0, 40.0, 90.0, math.inf)}
NOISY_ROT_MEDIAN_DEG, NOISY_TDIR_MEDIAN_DEG = 2.0, 2.0  # measured 1.0 / 0.9 deg
NOISY_RES_PX = 0.75  # measured max 0.49 px


# ------------------------------------------------------------------------------------------
# truth
# ------------------------------------------------------------------------------------------
def _plane_through(X: np.ndarray) -> tuple[np.ndarray, float]:
    c = X.mean(axis=0)
    n = np.linalg.svd(X - c)[2][2]
    d = float(n @ c)
    return (-n, -d) if d < 0 else (n, d)


def _scene(name: str, exact: bool = True, coplanar: bool = True):
    """camera, truth points (n, 3, F*), R, t, initial and desired pixels, plane.

    exact: images recomputed in float64 from the truth with ``R`` re-orthonormalized;
    coplanar: the plane marks first projected onto their least-squares plane (~5e-7 m).
    """
    sc = scenes.load(name)
    cam = Camera.from_dict(sc["camera"])
    X = np.array(sc["points"], dtype=float)
    R = np.array(sc["initial_pose"]["R"], dtype=float)
    t = np.array(sc["initial_pose"]["t"], dtype=float)
    plane = list(sc["plane"])
    if not exact:
        return cam, X, R, t, np.array(sc["initial"]), np.array(sc["desired"]), plane
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    if coplanar:
        n, d = _plane_through(X[plane])
        X[plane] -= np.outer(X[plane] @ n - d, n)
    pi, zi = cam.project((X - t) @ R)
    ps, zs = cam.project(X)
    assert np.all(zi > 0) and np.all(zs > 0)
    return cam, X, R, t, pi, ps, plane


def _truth(X: np.ndarray, R: np.ndarray, t: np.ndarray, plane) -> dict:
    n, d = _plane_through(X[list(plane)])
    return {"R": R, "t": t / d, "n": n, "kappa": (X @ n - d) / X[:, 2], "P": X / d}


def _check(r: Reconstruction, tr: dict, atol: float) -> None:
    np.testing.assert_allclose(r.rotation, tr["R"], rtol=0, atol=atol)
    np.testing.assert_allclose(r.translation, tr["t"], rtol=0, atol=atol)
    np.testing.assert_allclose(r.normal, tr["n"], rtol=0, atol=atol)
    np.testing.assert_allclose(r.parallax, tr["kappa"], rtol=0, atol=atol)
    np.testing.assert_allclose(r.points, tr["P"], rtol=0, atol=atol)
    assert abs(np.linalg.det(r.rotation) - 1.0) < 1e-12
    np.testing.assert_allclose(r.rotation.T @ r.rotation, np.eye(3), atol=1e-12)
    assert abs(np.linalg.norm(r.normal) - 1.0) < 1e-12
    if len(r.plane) == 3:
        np.testing.assert_array_equal(r.parallax[list(r.plane)], 0.0)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _rot_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R1.T @ R2) - 1.0) / 2.0))))


# ------------------------------------------------------------------------------------------
# exact data
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_plane_route_exact(name: str) -> None:
    cam, X, R, t, pi, ps, plane = _scene(name)
    r = reconstruct(cam, pi, ps, plane)
    assert r.method == "homography" and r.plane == tuple(plane) and r.warnings == ()
    _check(r, _truth(X, R, t, plane), ATOL)
    assert r.residual_px < RES_EXACT_PX


@pytest.mark.parametrize("name", NAMES)
def test_three_plane_marks_exact(name: str) -> None:
    cam, X, R, t, pi, ps, plane = _scene(name)
    r = reconstruct(cam, pi, ps, plane[:3])
    assert r.method == "essential" and r.plane == tuple(plane[:3])
    _check(r, _truth(X, R, t, plane[:3]), ATOL)
    assert r.residual_px < RES_EXACT_PX


@pytest.mark.parametrize("name", NAMES)
def test_plane_chosen_exact(name: str) -> None:
    cam, X, R, t, pi, ps, _ = _scene(name)
    r = reconstruct(cam, pi, ps, None)
    assert r.method == "essential"
    assert len(r.plane) == 3 and len(set(r.plane)) == 3
    assert all(0 <= i < len(X) for i in r.plane)
    _check(r, _truth(X, R, t, r.plane), ATOL)
    assert r.residual_px < RES_EXACT_PX


@pytest.mark.parametrize("name", NAMES)
def test_scene_file_pixels(name: str) -> None:
    cam, X, R, t, pi, ps, plane = _scene(name, exact=False)
    for pl in (plane, plane[:3]):
        r = reconstruct(cam, pi, ps, pl)
        _check(r, _truth(X, R, t, pl), FILE_ATOL)
        assert r.residual_px < 1e-5


@pytest.mark.parametrize("name", NAMES)
def test_homography_and_reprojection(name: str) -> None:
    cam, X, R, t, pi, ps, plane = _scene(name)
    for pl in (plane, plane[:3]):
        r = reconstruct(cam, pi, ps, pl)
        G = r.homography
        # p_i ~ +G p* for the marks of the plane
        q = np.column_stack([ps, np.ones(len(ps))]) @ G.T
        assert np.all(q[list(pl), 2] > 0)
        np.testing.assert_allclose(q[list(pl), :2] / q[list(pl), 2:], pi[list(pl)], atol=1e-7)
        H = cam.K_inv @ G @ cam.K
        assert abs(np.linalg.svd(H, compute_uv=False)[1] - 1.0) < 1e-12
        np.testing.assert_allclose(
            H, compose_homography(r.rotation, r.translation, r.normal), atol=1e-12
        )
        # X_c / d* = R^T (P - t_d) reproduces the initial image, P the desired one
        pix_i, z_i = cam.project((r.points - r.translation) @ r.rotation)
        pix_s, z_s = cam.project(r.points)
        assert np.all(z_i > 0) and np.all(z_s > 0)
        np.testing.assert_allclose(pix_i, pi, atol=1e-8)
        np.testing.assert_allclose(pix_s, ps, atol=1e-8)
        # P_j = m*_j / (n*^T m*_j - kappa_j)
        m = np.column_stack([cam.normalize(ps), np.ones(len(ps))])
        np.testing.assert_allclose(r.points, m / (m @ r.normal - r.parallax)[:, None], atol=1e-10)
    G_dlt, rms = estimate_homography(ps[plane], pi[plane])
    assert rms < 1e-8
    np.testing.assert_allclose(G_dlt / G_dlt[2, 2], G / G[2, 2], atol=1e-8)


def test_estimate_homography_reports_transfer_error() -> None:
    cam, X, R, t, pi, ps, plane = _scene("paper-like")
    _, rms = estimate_homography(ps[plane + [4]], pi[plane + [4]])
    assert rms > sr.COPLANAR_TOL_PX


# ------------------------------------------------------------------------------------------
# homography decomposition
# ------------------------------------------------------------------------------------------
def _random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(size=3) * rng.uniform(0.1, 1.5)).as_matrix()
    t = rng.normal(size=3) * rng.uniform(0.05, 1.5)
    n = rng.normal(size=3)
    n[2] = abs(n[2]) + 0.5
    return R, t, n / np.linalg.norm(n)


def test_decompose_homography_round_trip() -> None:
    rng = np.random.default_rng(20240611)
    for _ in range(200):
        R, t, n = _random_pose(rng)
        H = compose_homography(R, t, n)
        sols = decompose_homography(H * rng.uniform(0.1, 10.0))  # positive scale allowed
        assert len(sols) == 4
        for Rs, ts, ns in sols:  # all explain H
            assert abs(np.linalg.det(Rs) - 1.0) < 1e-9
            np.testing.assert_allclose(compose_homography(Rs, ts, ns), H, atol=1e-9)
        err = min(
            max(np.abs(Rs - R).max(), np.abs(ts - t).max(), np.abs(ns - n).max())
            for Rs, ts, ns in sols
        )
        assert err < 1e-8


def test_decompose_homography_pure_rotation() -> None:
    rng = np.random.default_rng(7)
    R, _, _ = _random_pose(rng)
    sols = decompose_homography(2.5 * R.T)
    assert len(sols) == 1
    np.testing.assert_allclose(sols[0][0], R, atol=1e-12)
    np.testing.assert_array_equal(sols[0][1], 0.0)


def test_decompose_homography_rejects_bad_matrix() -> None:
    with pytest.raises(InvalidInput, match="3x3"):
        decompose_homography(np.eye(2))
    with pytest.raises(DegenerateConfiguration, match="rank"):
        decompose_homography(np.outer([1.0, 2, 3], [0.0, 0, 1]))


# ------------------------------------------------------------------------------------------
# noisy data
# ------------------------------------------------------------------------------------------
@functools.cache
def _noisy_runs(name: str) -> tuple:
    """Reconstructions of the scene with 0.5 px noise: (plane, seed, result, truth) per run
    (cached, so that the medians below do not depend on the test order)."""
    cam, X, R, t, pi, ps, plane = _scene(name)
    runs = []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        ni = pi + rng.normal(0.0, SIGMA, pi.shape)
        ns = ps + rng.normal(0.0, SIGMA, ps.shape)
        for pl in (plane, plane[:3], None):
            r = reconstruct(cam, ni, ns, pl)
            runs.append((pl, seed, r, _truth(X, R, t, r.plane)))
    return tuple(runs)


@pytest.mark.parametrize("name", NAMES)
def test_noisy(name: str) -> None:
    for pl, seed, r, tr in _noisy_runs(name):
        rot, tdir = _rot_deg(r.rotation, tr["R"]), _angle(r.translation, tr["t"])
        b_rot, b_tdir, b_n, b_tn = NOISY_BOUNDS_SCENE.get(name, NOISY_BOUNDS)
        assert rot < b_rot, (pl, seed)
        assert tdir < b_tdir, (pl, seed)
        assert _angle(r.normal, tr["n"]) < b_n, (pl, seed)
        assert abs(np.linalg.norm(r.translation) / np.linalg.norm(tr["t"]) - 1) < b_tn
        assert 0.05 < r.residual_px < NOISY_RES_PX, (pl, seed)


def test_noisy_medians() -> None:
    runs = [run for name in NAMES for run in _noisy_runs(name)]
    rot = [_rot_deg(r.rotation, tr["R"]) for _, _, r, tr in runs]
    tdir = [_angle(r.translation, tr["t"]) for _, _, r, tr in runs]
    assert np.median(rot) < NOISY_ROT_MEDIAN_DEG
    assert np.median(tdir) < NOISY_TDIR_MEDIAN_DEG


def test_refinement_improves_noisy_and_keeps_exact() -> None:
    lin, ref = [], []
    for name in NAMES[::3]:
        cam, X, R, t, pi, ps, plane = _scene(name)
        for pl in (plane, plane[:3]):
            a = dispatch(cam, pi, ps, pl, refine=False)
            b = reconstruct(cam, pi, ps, pl)
            assert b.residual_px <= a.residual_px + 1e-12
            _check(b, _truth(X, R, t, pl), ATOL)
            rng = np.random.default_rng(11)
            ni = pi + rng.normal(0.0, SIGMA, pi.shape)
            ns = ps + rng.normal(0.0, SIGMA, ps.shape)
            a = dispatch(cam, ni, ns, pl, refine=False)
            b = reconstruct(cam, ni, ns, pl)
            assert b.residual_px < a.residual_px
            lin.append(_rot_deg(a.rotation, R))
            ref.append(_rot_deg(b.rotation, R))
    assert np.mean(ref) < np.mean(lin)


# ------------------------------------------------------------------------------------------
# special configurations
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plane", [[0, 1, 2, 3], [0, 1, 2], None])
def test_coincident_images(plane) -> None:
    cam, X, R, t, pi, ps, _ = _scene("paper-like")
    r = reconstruct(cam, ps, ps.copy(), plane)
    np.testing.assert_array_equal(r.rotation, np.eye(3))
    np.testing.assert_array_equal(r.translation, 0.0)
    np.testing.assert_array_equal(r.normal, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(r.parallax, 0.0)
    m = cam.normalize(ps)
    np.testing.assert_allclose(r.points, np.column_stack([m, np.ones(len(m))]))
    np.testing.assert_array_equal(r.homography, np.eye(3))
    assert r.residual_px == 0.0
    assert any("coincide" in w for w in r.warnings)
    assert len(r.plane) == (3 if plane is None else len(plane))


def test_planar_only_target_is_ambiguous() -> None:
    seen = 0
    for name in NAMES:
        cam, X, R, t, pi, ps, plane = _scene(name)
        r = reconstruct(cam, pi[plane], ps[plane], [0, 1, 2, 3])
        assert r.residual_px < 1e-9
        if not r.warnings:  # only one physically valid solution: it is the truth
            _check(r, _truth(X[plane], R, t, [0, 1, 2, 3]), ATOL)
            continue
        seen += 1
        assert "ambiguous" in r.warnings[0] and "planar" in r.warnings[0]
        H = cam.K_inv @ r.homography @ cam.K
        m = np.column_stack([cam.normalize(ps[plane]), np.ones(4)])
        valid_nz = [n[2] for _, _, n in decompose_homography(H) if np.all(m @ n > 0)]
        assert r.normal[2] >= max(valid_nz) - 1e-12
    assert seen > 0


def test_pure_rotation() -> None:
    cam, X, R, t, pi, ps, plane = _scene("paper-like")
    pi_rot, _ = cam.project(X @ R)  # camera rotated about the F* origin
    r = reconstruct(cam, pi_rot, ps, plane)
    np.testing.assert_allclose(r.rotation, R, atol=1e-9)
    np.testing.assert_array_equal(r.translation, 0.0)
    assert any("pure rotation" in w for w in r.warnings)
    r = reconstruct(cam, pi_rot, ps, None)  # general route falls back
    assert r.method == "homography"
    np.testing.assert_allclose(r.rotation, R, atol=1e-9)
    assert r.residual_px < 1e-9


def test_all_marks_coplanar_without_plane() -> None:
    cam, X, R, t, pi, ps, plane = _scene("mixed-1-002")
    rng = np.random.default_rng(5)
    n, d = _plane_through(X[plane])
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    Y = n * d + rng.uniform(-0.1, 0.1, (10, 1)) * e1 + rng.uniform(-0.1, 0.1, (10, 1)) * e2
    qi, _ = cam.project((Y - t) @ R)
    qs, _ = cam.project(Y)
    r = reconstruct(cam, qi, qs, None)
    assert r.method == "homography" and r.plane == tuple(range(10))
    assert any("one homography" in w for w in r.warnings)
    assert r.residual_px < 1e-9
    np.testing.assert_allclose(r.parallax, 0.0, atol=1e-12)


# ------------------------------------------------------------------------------------------
# bad inputs
# ------------------------------------------------------------------------------------------
@pytest.fixture()
def good():
    cam, X, R, t, pi, ps, plane = _scene("paper-like")
    return cam, pi, ps, plane


def test_error_wrong_shape_initial(good) -> None:
    cam, pi, ps, plane = good
    with pytest.raises(InvalidInput, match="shape") as e:
        reconstruct(cam, np.column_stack([pi, pi[:, :1]]), ps, plane)
    assert e.value.details["field"] == "initial"


def test_error_wrong_shape_desired(good) -> None:
    cam, pi, ps, plane = good
    with pytest.raises(InvalidInput, match="shape") as e:
        reconstruct(cam, pi, ps.ravel(), plane)
    assert e.value.details["field"] == "desired"


def test_error_not_numbers(good) -> None:
    cam, pi, ps, plane = good
    with pytest.raises(InvalidInput, match="pixel") as e:
        reconstruct(cam, [["a", "b"]] * len(ps), ps, plane)
    assert e.value.details["field"] == "initial"


def test_error_non_finite(good) -> None:
    cam, pi, ps, plane = good
    bad = ps.copy()
    bad[5, 1] = np.nan
    with pytest.raises(InvalidInput, match="non-finite") as e:
        reconstruct(cam, pi, bad, plane)
    assert e.value.details["field"] == "desired" and "[5]" in e.value.message


def test_error_count_mismatch(good) -> None:
    cam, pi, ps, plane = good
    with pytest.raises(InvalidInput, match="same marks"):
        reconstruct(cam, pi, ps[:-1], plane)


def test_error_not_a_camera(good) -> None:
    _, pi, ps, plane = good
    with pytest.raises(InvalidInput, match="Camera"):
        reconstruct({"fx": 800}, pi, ps, plane)  # type: ignore[arg-type]


@pytest.mark.parametrize("plane", [[0, 1, 2, 11], [-1, 0, 1, 2]])
def test_error_plane_out_of_range(good, plane) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(InvalidInput, match="out of range") as e:
        reconstruct(cam, pi, ps, plane)
    assert e.value.details["field"] == "plane"


def test_error_plane_repeated(good) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(InvalidInput, match="repeated") as e:
        reconstruct(cam, pi, ps, [0, 1, 2, 2])
    assert e.value.details["field"] == "plane"


def test_error_plane_not_integers(good) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(InvalidInput, match="integers"):
        reconstruct(cam, pi, ps, [0, 1, 2.5, 3])
    with pytest.raises(InvalidInput, match="list"):
        reconstruct(cam, pi, ps, 3)  # type: ignore[arg-type]


def test_error_too_few_marks(good) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(DegenerateConfiguration, match="at least 4 marks"):
        reconstruct(cam, pi[:3], ps[:3], [0, 1, 2])


def test_error_plane_too_small(good) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(DegenerateConfiguration, match="at least 3"):
        reconstruct(cam, pi, ps, [0, 1])


@pytest.mark.parametrize("plane", [None, [0, 1, 2]])
def test_error_general_route_needs_eight(good, plane) -> None:
    cam, pi, ps, _ = good
    with pytest.raises(DegenerateConfiguration, match="at least 8"):
        reconstruct(cam, pi[:7], ps[:7], plane)


@pytest.mark.parametrize("image", ["initial", "desired"])
def test_error_duplicate_marks(good, image) -> None:
    cam, pi, ps, plane = good
    pi, ps = pi.copy(), ps.copy()
    target = pi if image == "initial" else ps
    target[7] = target[2] + 1e-7
    with pytest.raises(DegenerateConfiguration, match="duplicate") as e:
        reconstruct(cam, pi, ps, plane)
    assert image in e.value.message and "2 and 7" in e.value.message


def _paper_like_images(cam, edit):
    """Initial and desired pixels of paper-like's marks after ``edit(X)`` moved some."""
    sc = scenes.load("paper-like")
    X = np.array(sc["points"])
    R = np.array(sc["initial_pose"]["R"])
    t = np.array(sc["initial_pose"]["t"])
    edit(X)
    return cam.project((X - t) @ R)[0], cam.project(X)[0]


def test_error_plane_collinear(good) -> None:
    cam, pi, ps, plane = good

    def line(X):
        X[[1, 2, 3]] = X[0] + np.outer([0.3, 0.6, 1.0], X[2] - X[0])  # a 3-D line

    qi, qs = _paper_like_images(cam, line)
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        reconstruct(cam, qi, qs, plane)
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        reconstruct(cam, qi, qs, [0, 1, 2])


def test_error_three_of_four_plane_marks_collinear(good) -> None:
    cam, pi, ps, plane = good

    def midpoint(X):
        X[3] = 0.5 * (X[0] + X[2])

    qi, qs = _paper_like_images(cam, midpoint)
    with pytest.raises(DegenerateConfiguration, match="three of the four plane marks"):
        reconstruct(cam, qi, qs, plane)


def test_error_plane_not_coplanar(good) -> None:
    cam, pi, ps, plane = good
    with pytest.raises(DegenerateConfiguration, match="not coplanar") as e:
        reconstruct(cam, pi, ps, plane + [4])
    assert "[0, 1, 2, 3, 4]" in e.value.message


@pytest.mark.parametrize("plane", [[0, 1, 2, 3], [0, 1, 2]])
def test_error_no_physical_solution(plane) -> None:
    sc = scenes.load("paper-like")
    cam = Camera.from_dict(sc["camera"])
    X = np.array(sc["points"])
    R = np.array(sc["initial_pose"]["R"])
    t = np.array(sc["initial_pose"]["t"])
    X[5] = -X[5]  # same desired pixel, but behind the desired camera
    qi, _ = cam.project((X - t) @ R)
    qs, _ = cam.project(X)
    with pytest.raises(ReconstructionFailed, match="no physically valid") as e:
        reconstruct(cam, qi, qs, plane)
    assert e.value.code == "reconstruction_failed"


# ------------------------------------------------------------------------------------------
# noisy plane seen nearly edge-on: the homography route fails, the fallback reconstructs
# ------------------------------------------------------------------------------------------
# Generated scene occlusion-1-092 (``scenes.generator.generate(200, 1, "occlusion")``), true
# intrinsics: its reference face P1 (marks 0-3) is seen nearly edge-on from the initial camera
# (the four marks within 4 px of one image column over 180 px).  Its truth, marks in meters in
# F* (rounded to 1e-6 m) and the initial pose ``X* = R X_c + t``:
EDGE_ON_CAMERA = {
    "fx": 800.0,
    "fy": 800.0,
    "cx": 320.0,
    "cy": 240.0,
    "skew": 0.0,
    "width": 640,
    "height": 480,
}
EDGE_ON_POINTS = np.array(
    [
        [-0.066027, 0.073685, 0.479595],
        [0.047545, 0.076844, 0.516893],
        [0.059880, -0.065895, 0.510688],
        [-0.058484, -0.053990, 0.472905],
        [-0.139262, 0.003840, 0.425843],
        [-0.071378, 0.019216, 0.423067],
        [-0.068494, -0.052898, 0.423498],
        [-0.133894, -0.060128, 0.426115],
        [0.043261, -0.007169, 0.490030],
        [0.097091, -0.039972, 0.462068],
        [0.061445, -0.061437, 0.469702],
    ]
)
EDGE_ON_R = np.array(
    [
        [0.300046114915, -0.237413819162, 0.923908549260],
        [0.051122718161, 0.971144209042, 0.232949335548],
        [-0.952553828722, -0.022662826733, 0.303525286709],
    ]
)
EDGE_ON_T = np.array([-0.677004270, -0.180726848, 0.248080192])
EDGE_ON_PLANE = [0, 1, 2, 3]
# Its exact images plus 1 px Gaussian noise on both (np.random.default_rng(seed), rounded to
# 1e-3 px), for three seeds on which the homography route has no physically valid solution:
# seed -> (initial, desired, why the homography route fails).
EDGE_ON_NOISY = {
    6: (
        [
            [293.155, 353.322],
            [292.300, 310.912],
            [297.461, 170.850],
            [294.243, 206.997],
            [322.250, 304.610],
            [350.824, 295.263],
            [346.456, 210.246],
            [318.783, 219.546],
            [315.663, 233.654],
            [355.033, 190.273],
            [336.138, 172.809],
        ],
        [
            [209.944, 363.194],
            [391.987, 357.201],
            [414.159, 135.911],
            [222.272, 149.062],
            [58.686, 247.423],
            [185.922, 276.183],
            [191.698, 139.548],
            [68.399, 126.434],
            [391.224, 228.332],
            [487.236, 172.796],
            [424.290, 135.244],
        ],
        "puts some plane marks behind the initial camera",
    ),
    2: (
        [
            [292.291, 351.023],
            [294.440, 308.609],
            [298.247, 170.642],
            [293.263, 206.274],
            [322.241, 303.505],
            [351.623, 296.026],
            [346.974, 209.074],
            [319.819, 218.175],
            [314.915, 231.248],
            [355.186, 187.997],
            [337.885, 173.813],
        ],
        [
            [210.193, 363.323],
            [392.575, 359.715],
            [415.860, 135.135],
            [219.334, 147.162],
            [59.220, 247.343],
            [186.105, 277.059],
            [190.823, 140.358],
            [68.454, 127.983],
            [389.496, 227.875],
            [488.341, 172.596],
            [423.889, 134.281],
        ],
        "every decomposition of the plane homography puts some mark behind a camera",
    ),
    32: (
        [
            [293.011, 352.297],
            [294.828, 311.703],
            [295.797, 167.669],
            [295.267, 205.976],
            [319.894, 303.000],
            [350.026, 296.678],
            [348.630, 210.174],
            [318.931, 218.742],
            [314.148, 232.038],
            [354.393, 187.682],
            [338.327, 173.305],
        ],
        [
            [209.981, 362.312],
            [393.041, 358.578],
            [414.461, 137.992],
            [221.606, 148.113],
            [61.175, 248.054],
            [185.970, 275.789],
            [190.369, 140.683],
            [66.884, 126.340],
            [391.026, 230.718],
            [488.522, 169.757],
            [423.436, 136.339],
        ],
        "nearly collinear",
    ),
}
# Bounds on the error against the truth at this noise level, measured on this scene: over 400
# draws of 1 px noise (seeds 0-399 as above; docs/reconstruction.md, "Fallback") the old code
# refused 85, and the reconstruction (the route, or for those 85 the fallback) is off by at
# most 9.2 deg in rotation (fallback: 8.5), 0.12 in the scaled marks (|P_j| ~ 1; fallback:
# 0.065) and 10.0 deg in the normal (fallback: 7.9), residual 0.90 px at most.  The bounds
# leave ~25 % over those maxima and are far below the error of a wrong solution (the twin
# decomposition: tens of degrees).  The residual: 1 px noise, 7 of 44 coordinates redundant.
EDGE_ON_ROT_DEG, EDGE_ON_P, EDGE_ON_N_DEG, EDGE_ON_RES_PX = 12.0, 0.15, 12.0, 1.0


def _edge_on(seed: int) -> tuple[Camera, np.ndarray, np.ndarray, str]:
    ini, des, why = EDGE_ON_NOISY[seed]
    return Camera.from_dict(EDGE_ON_CAMERA), np.array(ini), np.array(des), why


def _edge_on_truth() -> dict:
    """R, t_d, n* and P_j = X*_j / d* of the scene, d* the distance of the desired camera's
    origin to the plane through the plane marks."""
    return _truth(EDGE_ON_POINTS, EDGE_ON_R, EDGE_ON_T, EDGE_ON_PLANE)


def _check_edge_on(r: Reconstruction, cam: Camera, ini: np.ndarray, des: np.ndarray) -> None:
    """The contract of a Reconstruction, and its error against the truth."""
    tr = _edge_on_truth()
    assert r.plane == tuple(EDGE_ON_PLANE)
    assert abs(np.linalg.det(r.rotation) - 1.0) < 1e-12
    np.testing.assert_allclose(r.rotation.T @ r.rotation, np.eye(3), atol=1e-12)
    assert abs(np.linalg.norm(r.normal) - 1.0) < 1e-12
    np.testing.assert_array_equal(r.parallax[EDGE_ON_PLANE], 0.0)
    np.testing.assert_allclose(r.points[EDGE_ON_PLANE] @ r.normal, 1.0, atol=1e-12)
    G = cam.K @ compose_homography(r.rotation, r.translation, r.normal) @ cam.K_inv
    np.testing.assert_allclose(r.homography, G, atol=1e-9 * np.abs(G).max())
    assert r.residual_px == pytest.approx(
        residual_px(cam, r.rotation, r.translation, r.points, ini, des), rel=1e-12
    )
    assert 0.1 < r.residual_px < EDGE_ON_RES_PX
    assert _rot_deg(r.rotation, tr["R"]) < EDGE_ON_ROT_DEG
    assert np.max(np.linalg.norm(r.points - tr["P"], axis=1)) < EDGE_ON_P
    assert _angle(r.normal, tr["n"]) < EDGE_ON_N_DEG


@pytest.mark.parametrize("seed", [6, 2])
def test_noisy_plane_marks_behind_camera_falls_back_to_essential_route(seed: int) -> None:
    """Regression: 1 px noise on a plane seen nearly edge-on flips the orientation of the plane
    marks' triangles in one image; the plane homography then puts some plane marks behind the
    initial camera (or every decomposition puts a mark behind a camera), and the valid scene
    used to be refused with ReconstructionFailed."""
    cam, ini, des, why = _edge_on(seed)
    with pytest.raises(ReconstructionFailed, match=why):  # the route alone still fails
        homography_route(cam, ini, des, tuple(EDGE_ON_PLANE), [], refine=True)
    r = reconstruct(cam, ini, des, EDGE_ON_PLANE)
    assert r.method == "essential"
    assert len(r.warnings) == 1
    w = r.warnings[0]
    assert w.startswith("fallback from the homography method") and why in w
    assert "essential-matrix method over all 11 marks" in w
    _check_edge_on(r, cam, ini, des)


def test_noisy_nearly_collinear_plane_marks_fall_back_to_essential_route() -> None:
    """Regression: the same noise can leave three of the four plane marks nearly collinear in
    the initial image (measure below COLLINEAR_TOL), which used to be refused as collinear."""
    cam, ini, des, _ = _edge_on(32)
    assert collinearity(ini[[0, 2, 3]]) < sr.COLLINEAR_TOL  # the old refusal
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        check_plane_shape(tuple(EDGE_ON_PLANE), ini, des)
    r = reconstruct(cam, ini, des, EDGE_ON_PLANE)
    assert r.method == "essential"
    assert len(r.warnings) == 1 and "[0, 2, 3], are nearly collinear" in r.warnings[0]
    _check_edge_on(r, cam, ini, des)


def test_exactly_collinear_plane_marks_with_noise_elsewhere_are_refused() -> None:
    """Only nearly collinear plane marks fall back: marks collinear to round-off are still
    refused, whatever the other marks (n = 11 >= 8 here)."""
    cam, ini, des, _ = _edge_on(32)
    ini = ini.copy()
    ini[3] = ini[0] + 0.25 * (ini[2] - ini[0])  # on the line of marks 0 and 2
    with pytest.raises(DegenerateConfiguration, match=r"\[0, 2, 3\], are collinear"):
        reconstruct(cam, ini, des, EDGE_ON_PLANE)


# a permutation of the 11 marks (np.random.default_rng(0).permutation(11)), and a plane mark
# exchanged with an off-plane mark
EDGE_ON_WRONG = {
    "permuted": [4, 6, 7, 2, 0, 3, 5, 10, 9, 8, 1],
    "swapped": [4, 1, 2, 3, 0, 5, 6, 7, 8, 9, 10],
}


@pytest.mark.parametrize("wrong", sorted(EDGE_ON_WRONG))
def test_noisy_plane_fallback_refuses_permuted_correspondences(wrong: str) -> None:
    """Wrong correspondences make the homography route fail too, but no fallback explains them
    within FALLBACK_MAX_PX: still refused, by reconstruct and by the planner."""
    from vsplan.planner.pipeline import plan

    cam, ini, des, _ = _edge_on(6)
    bad = ini[EDGE_ON_WRONG[wrong]]
    with pytest.raises(ReconstructionFailed, match="no physically valid") as info:
        reconstruct(cam, bad, des, EDGE_ON_PLANE)
    assert "no fallback" in info.value.message and info.value.code == "reconstruction_failed"
    with pytest.raises(ReconstructionFailed):
        plan(
            {
                "camera": cam.to_dict(),
                "initial": bad.tolist(),
                "desired": des.tolist(),
                "plane": EDGE_ON_PLANE,
            }
        )


def test_noisy_plane_marks_behind_camera_are_planned() -> None:
    """The planner plans the fallback's reconstruction and passes its warning on."""
    from vsplan.planner.pipeline import plan

    cam, ini, des, why = _edge_on(6)
    p = plan(
        {
            "camera": cam.to_dict(),
            "initial": ini.tolist(),
            "desired": des.tolist(),
            "plane": EDGE_ON_PLANE,
        }
    )
    assert p.reconstruction.method == "essential"
    assert any(w.startswith("fallback from the homography method") and why in w for w in p.warnings)


@pytest.mark.parametrize("size", [3, 4, 11])
def test_the_batched_collinearity_is_each_sets_own_svd(size):
    """``collinearities`` (one batched SVD) against the singular values of each centered set
    on its own, bit for bit: generic, nearly collinear and coincident sets."""
    rng = np.random.default_rng(size)
    sets = rng.uniform(0.0, 640.0, (60, size, 2))
    sets[20:40, :, 1] = 2.0 * sets[20:40, :, 0] + 1e-7 * rng.standard_normal((20, size))
    sets[40:45] = sets[40:45, :1]  # every mark of the set at one pixel
    got = collinearities(sets)
    for k, pts in enumerate(sets):
        s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        assert got[k] == (s[1] / s[0] if s[0] > 0 else 0.0), k
        assert collinearity(pts) == got[k]
    assert (got[20:45] < 1e-6).all() and (got[:20] > 1e-3).all()


@pytest.mark.parametrize(
    "shapes",
    [((3,), (3,)), ((11, 3), (11, 3)), ((11, 3), (3,)), ((3,), (5, 3)), ((2, 4, 3), (4, 3))],
)
def test_the_cross_product_is_numpys_bit_for_bit(shapes):
    """``geometry.cross`` against ``np.cross`` (the oracle), broadcast both ways, on generic
    values, values of very different sizes and exactly parallel vectors."""
    rng = np.random.default_rng(len(shapes[0]) * 10 + len(shapes[1]))
    a = rng.standard_normal(shapes[0]) * 10.0 ** rng.integers(-8, 8, shapes[0])
    b = rng.standard_normal(shapes[1]) * 10.0 ** rng.integers(-8, 8, shapes[1])
    got = cross(a, b)
    assert got.shape == np.cross(a, b).shape
    np.testing.assert_array_equal(got, np.cross(a, b))
    np.testing.assert_array_equal(cross(a, 3.0 * a), np.cross(a, 3.0 * a))
    # the right-hand rule, independently of numpy
    np.testing.assert_array_equal(cross([1.0, 0, 0], [0, 1.0, 0]), [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="3-vectors"):
        cross(np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="3-vectors"):
        cross(np.ones(2), np.ones(3))
