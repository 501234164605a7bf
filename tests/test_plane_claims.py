"""What a request claims about planes: coplanar ``plane`` marks, opaque occlusion faces.

The scenes here are exact copies of the shipped scenes (``exact_scene``) with one plane mark,
mark 3, moved off the plane of the other plane marks along that plane's normal by a given
fraction of its distance d* to the desired camera, and both images re-projected with the true
pose.  ``n`` marks: the first ``n`` of the scene's 11, plus the center of face P2 as a 12th;
with five plane marks, a point of face P1 replaces the last of them.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.planner import plan
from vsplan.planner.barriers import OcclusionConstraint
from vsplan.planner.camera import Camera
from vsplan.planner.errors import DegenerateConfiguration
from vsplan.planner.plane_check import (
    COPLANAR_TOL,
    PLANE_WARN_TOL,
    face_orientation_warnings,
    signed_area,
)
from vsplan.planner.scaled_reconstruction import measure_plane_offset, reconstruct

from conftest import SCENE_NAMES, exact_scene, load_scene, request_of, truth_of


def _project(scene: dict, X: np.ndarray) -> dict:
    """The exact ``scene`` with marks ``X`` (n, 3, F*, meters) and their exact images."""
    tr = truth_of(scene)
    R, t = tr.R, tr.t
    out = dict(scene)
    out["points"] = X.tolist()
    for key, (Rk, tk) in (("initial", (R, t)), ("desired", (np.eye(3), np.zeros(3)))):
        Xc = (X - tk) @ Rk
        uvw = Xc @ tr.K.T
        out[key] = (uvw[:, :2] / uvw[:, 2:3]).tolist()
    return out


def _off_plane(name: str, n: int, offset: float, plane_marks: int = 4) -> dict:
    """Scene ``name`` with ``n`` marks and mark 3 ``offset`` d* off the plane of the others."""
    sc = exact_scene(load_scene(name))
    X = np.array(sc["points"])
    X = np.vstack([X, X[[4, 5, 6, 7]].mean(axis=0)])[:n]  # 12th mark: center of P2
    plane = [0, 1, 2, 3]
    if plane_marks == 5:  # a point of face P1, last
        c = sc["points"]
        q = (
            0.28 * np.array(c[0])
            + 0.12 * np.array(c[1])
            + 0.18 * np.array(c[2])
            + 0.42 * np.array(c[3])
        )
        X = np.vstack([X[: n - 1], q])
        plane.append(n - 1)
    Q = X[[j for j in plane if j != 3]]
    nrm = np.linalg.svd(Q - Q.mean(axis=0))[2][-1]
    d = float(nrm @ Q.mean(axis=0))
    nrm, d = (nrm, d) if d > 0 else (-nrm, -d)
    X[3] += offset * d * nrm
    out = _project(sc, X)
    out["plane"] = plane
    out["occlusions"] = [
        o for o in sc["occlusions"] if o["point"] < n - (plane_marks == 5) and max(o["polygon"]) < n
    ]
    return out


def _noisy(scene: dict, sigma: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    out = dict(scene)
    for key in ("initial", "desired"):
        p = np.array(scene[key])
        out[key] = (p + rng.normal(scale=sigma, size=p.shape)).tolist()
    return out


def _plane_warnings(p) -> list[str]:
    return [w for w in p.warnings if "coplanar" in w]


# -- the reference plane ------------------------------------------------------------------
@pytest.mark.parametrize("n,offset", [(7, 0.02), (8, 0.05), (12, 0.05), (12, 0.10)])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_four_plane_marks_off_their_plane_are_refused(name, n, offset):
    """Mark 3 2-10 % of d* off the plane of marks 0-2: refused on every request (the
    12-mark, 10 % case was planned on ``mixed-1-005`` with the rotation 0.5 deg off)."""
    with pytest.raises(DegenerateConfiguration) as info:
        plan(request_of(_off_plane(name, n, offset)))
    err = info.value
    assert err.details.get("field") == "plane"
    assert "not coplanar" in err.message and "mark 3" in err.message
    assert f"{100 * offset:.1f} %" in err.message
    assert "[0, 1, 2]" in err.message


@pytest.mark.parametrize("n", [5, 8, 12])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_five_plane_marks_one_off_is_refused_and_named(name, n):
    """With five plane marks the mark off the plane is told from the others (the homography
    of the four others explains the images), also with only five marks in all."""
    sc = _off_plane(name, n, 0.05, plane_marks=5)
    with pytest.raises(DegenerateConfiguration) as info:
        plan(request_of(sc))
    err = info.value
    assert err.details.get("field") == "plane"
    assert "mark 3 " in err.message and "5.0 %" in err.message
    assert str(sorted(set(sc["plane"]) - {3})) in err.message


@pytest.mark.parametrize("n,plane_marks", [(6, 4), (8, 4), (12, 4), (5, 5), (12, 5)])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_a_small_offset_is_planned_with_a_warning(name, n, plane_marks):
    """0.5 % of d*, between the warning and the refusal thresholds: planned, with one
    warning that names the mark and its distance."""
    assert PLANE_WARN_TOL < 0.005 < COPLANAR_TOL
    p = plan(request_of(_off_plane(name, n, 0.005, plane_marks)))
    warns = _plane_warnings(p)
    assert len(warns) == 1, p.warnings
    assert "mark 3 " in warns[0] and "0.50 % of d*" in warns[0]


@pytest.mark.parametrize("exact", [False, True], ids=["file", "exact"])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_shipped_scenes_raise_no_plane_or_face_warning(name, exact):
    sc = load_scene(name)
    sc = exact_scene(sc) if exact else sc
    p = plan(request_of(sc))
    assert not _plane_warnings(p)
    assert not [w for w in p.warnings if "opposite sides" in w]
    cam = Camera.from_dict(sc["camera"])
    rec = reconstruct(cam, sc["initial"], sc["desired"], sc["plane"])
    m = measure_plane_offset(cam, sc["initial"], sc["desired"], sc["plane"], rec)
    assert m is not None and m.mark == 3 and m.others == (0, 1, 2) and m.dof == 6
    assert abs(m.offset) < 1e-5 and not m.significant


@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_pixel_noise_on_a_correct_plane_is_not_refused(name, sigma):
    """Gaussian pixel noise moves the measured offset of mark 3 well beyond 1 % of d* on
    some scenes (short baselines); the F test keeps it from being taken for a false plane."""
    sc = load_scene(name)
    cam = Camera.from_dict(sc["camera"])
    for seed in range(2):
        noisy = _noisy(sc, sigma, 7000 + seed)
        p = plan(request_of(noisy))
        assert not _plane_warnings(p)
        rec = reconstruct(cam, noisy["initial"], noisy["desired"], noisy["plane"])
        m = measure_plane_offset(cam, noisy["initial"], noisy["desired"], noisy["plane"], rec)
        assert m is not None and not m.significant


@pytest.mark.parametrize("name", ["mixed-1-000", "paper-like", "mixed-1-005"])
def test_five_marks_four_on_the_plane_cannot_be_tested(name):
    """Any five marks fit the general model exactly: the offset is the exact solution's, but
    with no redundancy left pixel noise could explain it as well, so nothing is said."""
    sc = _off_plane(name, 5, 0.005)
    cam = Camera.from_dict(sc["camera"])
    rec = reconstruct(cam, sc["initial"], sc["desired"], sc["plane"])
    m = measure_plane_offset(cam, sc["initial"], sc["desired"], sc["plane"], rec)
    assert m is not None and m.dof == 0 and not m.significant
    assert m.offset == pytest.approx(0.005, abs=1e-6)
    assert not _plane_warnings(plan(request_of(sc)))


# -- opaque faces -----------------------------------------------------------------------
def test_signed_area_orientation():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [0.0, 3.0]])
    assert signed_area(square) == pytest.approx(6.0)
    assert signed_area(square[::-1]) == pytest.approx(-6.0)


def _face_between_the_cameras(name: str) -> dict:
    """Scene ``name`` with face P3 (marks 8, 9, 10) turned about its center so that its
    plane separates the initial and the desired camera centers; occlusion: mark 4 outside
    that triangle."""
    sc = exact_scene(load_scene(name))
    X = np.array(sc["points"])
    t = np.array(sc["initial_pose"]["t"])
    c = X[8:11].mean(axis=0)
    a, b = -c, t - c  # the two camera centers seen from the face
    nu = a / np.linalg.norm(a) - b / np.linalg.norm(b)
    nu /= np.linalg.norm(nu)
    X[8:11] -= np.outer((X[8:11] - c) @ nu, nu)
    out = _project(sc, X)
    out["occlusions"] = [{"point": 4, "polygon": [8, 9, 10], "min_distance": 1.0}]
    return out


@pytest.mark.parametrize("name", ["paper-like", "mixed-1-000", "hard-2-000"])
def test_a_face_seen_from_both_sides_is_warned(name):
    sc = _face_between_the_cameras(name)
    areas = [signed_area(np.array(sc[k])[8:11]) for k in ("initial", "desired")]
    assert areas[0] * areas[1] < 0
    p = plan(request_of(sc))
    warns = [w for w in p.warnings if "opposite sides" in w]
    assert len(warns) == 1 and "occlusion 0" in warns[0] and "[8, 9, 10]" in warns[0]


def test_face_orientation_warnings_name_each_flipped_polygon():
    initial = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0], [6.0, 5.0]])
    desired = initial.copy()
    desired[[1, 2]] = desired[[2, 1]]  # triangle 0-1-2 mirrored, 0-3-4 is degenerate
    occ = [
        OcclusionConstraint(3, (0, 1, 2), 1.0),
        OcclusionConstraint(1, (0, 3, 4), 1.0),
        OcclusionConstraint(4, (2, 1, 0), 1.0),
    ]
    warns = face_orientation_warnings(initial, desired, occ)
    assert [w.split(":")[0] for w in warns] == ["occlusion 0", "occlusion 2"]
    assert "[0, 1, 2]" in warns[0] and "[2, 1, 0]" in warns[1]


@pytest.mark.parametrize("n", [200, 256])
def test_a_large_noisy_planar_target_is_not_refused_as_not_coplanar(n):
    """Regression: the largest of n leave-one-out F statistics was tested as if it were one
    (no correction for the choice), so 0.1 px of noise on a flat grid of 200-256 marks was
    refused as "not coplanar" in a quarter of the seeds."""
    from vsplan.planner.pipeline import plan
    from vsplan.scenes.stress import refine_request

    for seed in range(4):
        r = refine_request(n) | {"refine": False}
        r["initial"] = (
            np.array(r["initial"]) + np.random.default_rng(seed).normal(0, 0.1, (n, 2))
        ).tolist()
        p = plan(r)
        assert not [w for w in p.warnings if "coplanar" in w], (seed, p.warnings)
