"""Each bad input gets its own clear, typed error (codes of the JSON contract)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from vsplan.planner.camera import Camera
from vsplan.planner.errors import (
    DegenerateConfiguration,
    InvalidInput,
    PlanningFailed,
    ReconstructionFailed,
)
from vsplan.planner.pipeline import plan
from vsplan.planner.potential_field import FieldSettings, plan_camera_path

from conftest import load_scene, request_of, truth_of


@pytest.fixture
def req() -> dict:
    return copy.deepcopy(request_of(load_scene("mixed-1-000")))


def _raises(req, exc_type, field=None, words=()):
    with pytest.raises(exc_type) as info:
        plan(req)
    err = info.value
    body = err.to_dict()
    assert body["code"] == exc_type.code and body["message"]
    if field is not None:
        assert body.get("field") == field, body
    for w in words:
        assert w in err.message.lower(), err.message
    return err


def test_missing_camera(req):
    del req["camera"]
    _raises(req, InvalidInput, "camera", ["camera"])


def test_camera_missing_intrinsic(req):
    del req["camera"]["fy"]
    _raises(req, InvalidInput, "camera", ["fy"])


def test_negative_focal_length(req):
    req["camera"]["fx"] = -800
    _raises(req, InvalidInput, "camera.fx", ["positive"])


def test_non_numeric_intrinsic(req):
    req["camera"]["cx"] = "320"
    _raises(req, InvalidInput, "camera.cx", ["number"])


def test_nan_pixel(req):
    req["initial"][3][1] = math.nan
    _raises(req, InvalidInput, "initial[3][1]", ["finite"])


def test_infinite_pixel(req):
    req["desired"][0][0] = math.inf
    _raises(req, InvalidInput, "desired[0][0]", ["finite"])


def test_pixel_not_a_pair(req):
    req["initial"][2] = [1.0, 2.0, 3.0]
    _raises(req, InvalidInput, "initial[2]", ["pair"])


def test_mismatched_lengths(req):
    req["desired"] = req["desired"][:-1]
    _raises(req, InvalidInput, "desired", ["10", "11"])


def test_mark_outside_the_image(req):
    req["initial"][4] = [650.0, 100.0]
    _raises(req, InvalidInput, "initial[4]", ["outside"])


def test_too_few_marks(req):
    req["initial"], req["desired"] = req["initial"][:3], req["desired"][:3]
    req["plane"], req["occlusions"] = None, []
    err = _raises(req, DegenerateConfiguration)
    assert "at least 4 marks" in err.message and "3" in err.message


def test_duplicate_marks(req):
    req["initial"][5] = list(req["initial"][4])
    req["desired"][5] = list(req["desired"][4])
    _raises(req, DegenerateConfiguration, words=["duplicate"])


def test_collinear_plane_marks(req):
    # four plane marks on one image line (in both images)
    for key in ("initial", "desired"):
        for k, j in enumerate(req["plane"]):
            req[key][j] = [100.0 + 50 * k, 200.0 + 10 * k]
    _raises(req, DegenerateConfiguration, words=["collinear"])


def test_plane_marks_not_coplanar(req):
    req["plane"] = [0, 1, 2, 4, 5]  # 4 and 5 lie on another face
    err = _raises(req, DegenerateConfiguration)
    assert "plane" in err.message.lower() or "coplanar" in err.message.lower()


def test_plane_index_out_of_range(req):
    req["plane"] = [0, 1, 2, 11]
    _raises(req, InvalidInput, "plane", ["out of range"])


def test_plane_index_repeated(req):
    req["plane"] = [0, 1, 2, 2]
    _raises(req, InvalidInput, "plane", ["repeat"])


def test_occlusion_point_out_of_range(req):
    req["occlusions"][0]["point"] = 99
    _raises(req, InvalidInput, "occlusions[0].point", ["out of range"])


def test_occlusion_polygon_too_small(req):
    req["occlusions"][0]["polygon"] = [0, 1]
    _raises(req, InvalidInput, "occlusions[0].polygon", ["3"])


def test_occlusion_point_is_its_own_vertex(req):
    req["occlusions"][0]["point"] = 0
    _raises(req, InvalidInput, "occlusions[0].point", ["vertex"])


def test_occlusion_violated_at_an_end(req):
    req["occlusions"][0]["min_distance"] = 500.0
    err = _raises(req, PlanningFailed, words=["min_distance"])
    assert err.reason == "infeasible_endpoint"


def test_bad_step(req):
    req["step"] = 0.0
    _raises(req, InvalidInput, "step")


def test_bad_boundary(req):
    req["boundary"] = "periodic"
    _raises(req, InvalidInput, "boundary", ["natural"])


def test_max_iterations_out_of_range(req):
    req["max_iterations"] = 10**6
    _raises(req, InvalidInput, "max_iterations")


def test_unknown_field(req):
    req["stepsize"] = 0.1
    _raises(req, InvalidInput, "stepsize", ["unknown"])


def test_bad_margin(req):
    req["visibility"] = {"enabled": True, "margin": 300.0}
    _raises(req, InvalidInput, "visibility.margin")


def test_max_iterations_reached_is_a_planning_failure_without_rescue(req):
    req["max_iterations"] = 10
    req["rescue"] = False
    err = _raises(req, PlanningFailed)
    assert err.reason == "max_iterations"
    assert err.to_dict()["reason"] == "max_iterations"


def test_max_iterations_reached_is_rescued_by_default(req):
    req["max_iterations"] = 10
    p = plan(req)
    assert p.method == "rescued" and p.diagnostics.refinement.accepted
    assert p.diagnostics.iterations == 10


@pytest.mark.parametrize("key", ["refine", "rescue"])
def test_refine_and_rescue_must_be_booleans(req, key):
    req[key] = 1
    _raises(req, InvalidInput, key)


def test_local_minimum_without_escape_is_reported_not_returned():
    tr = truth_of(load_scene("paper-like"))
    from vsplan.planner.barriers import OcclusionConstraint
    from vsplan.planner.parameterization import upsilon_from_pose

    occ = tuple(
        OcclusionConstraint(o["point"], tuple(o["polygon"]), o["min_distance"])
        for o in tr.scene["occlusions"]
    )
    cam = Camera.from_dict(tr.scene["camera"])
    ups = upsilon_from_pose(tr.R, tr.t_scaled)
    with pytest.raises(PlanningFailed) as info:
        plan_camera_path(cam, tr.X / tr.d_star, ups, FieldSettings(occlusions=occ, escape=False))
    assert info.value.reason == "local_minimum"
    # with the escape, the same problem plans
    path = plan_camera_path(cam, tr.X / tr.d_star, ups, FieldSettings(occlusions=occ))
    assert path.escapes >= 1 and np.allclose(path.path[-1], 0)


def test_reconstruction_failure_is_typed():
    # images that no rigid motion explains: the desired image mirrored left-right
    scene = load_scene("mixed-1-000")
    req = request_of(scene)
    req["desired"] = [[640.0 - u, v] for u, v in req["initial"]]
    with pytest.raises(ReconstructionFailed) as info:
        plan(req)
    assert info.value.code == "reconstruction_failed" and info.value.message


def test_inconsistent_images_are_rejected_not_planned(req):
    """Regression (review): a mirrored desired image, which no rigid motion explains, used to
    return an 'ok' plan with a 1.9 px residual."""
    req["desired"] = [[640.0 - u, v] for u, v in req["desired"]]
    err = _raises(req, ReconstructionFailed, words=["residual"])
    assert err.details["residual_px"] > 1.0


def test_one_wrong_correspondence_is_rejected(req):
    req["initial"][5] = [req["initial"][5][0] + 65.0, req["initial"][5][1]]
    _raises(req, ReconstructionFailed, words=["correspondences"])


def test_max_residual_px_is_a_request_option(req):
    req["initial"][5] = [req["initial"][5][0] + 65.0, req["initial"][5][1]]
    req["max_residual_px"] = 50.0
    assert plan(req).reconstruction.residual_px > 1.0


@pytest.mark.parametrize("seed", [-1, 2**63])
def test_seed_out_of_range(req, seed):
    """Regression (review): a negative seed crashed with numpy's bare ValueError."""
    req["seed"] = seed
    _raises(req, InvalidInput, "seed")


@pytest.mark.parametrize("value", [1e300, 1e-200, 0.0, -1.0])
def test_frame_period_out_of_range(req, value):
    """Regression (review): 1e-200 returned an 'ok' plan full of NaN, 1e300 crashed."""
    req["frame_period"] = value
    _raises(req, InvalidInput, "frame_period")


@pytest.mark.parametrize("value", [1e-300, 0.5, 2.0])
def test_step_out_of_range(req, value):
    req["step"] = value
    _raises(req, InvalidInput, "step")


def test_negative_min_distance(req):
    req["occlusions"][0]["min_distance"] = -1.0
    _raises(req, InvalidInput, "occlusions[0].min_distance")


@pytest.mark.parametrize("attr", ["influence", "weight"])
def test_non_positive_occlusion_influence_or_weight(req, attr):
    req["occlusions"][0][attr] = 0.0
    _raises(req, InvalidInput, f"occlusions[0].{attr}", ["positive"])


def test_absurd_camera(req):
    req["camera"]["width"] = 1e300
    _raises(req, InvalidInput, "camera.width")


def test_general_target_needs_eight_marks(req):
    for key in ("initial", "desired"):
        req[key] = req[key][:7]
    req["occlusions"] = []
    req["plane"] = None
    _raises(req, DegenerateConfiguration, words=["8"])


def test_three_plane_marks_need_eight_marks(req):
    for key in ("initial", "desired"):
        req[key] = req[key][:7]
    req["occlusions"] = []
    req["plane"] = [0, 1, 2]
    _raises(req, DegenerateConfiguration, words=["8"])


def test_mark_on_the_image_limit_at_an_end_is_infeasible(req):
    req = _shifted(req, truth_of(load_scene("mixed-1-000")), 1e-9)
    err = _raises(req, PlanningFailed, words=["image limit"])
    assert err.reason == "infeasible_endpoint"


def _shifted(req, tr, u_min):
    """The scene seen by a camera whose cx is shifted so that the leftmost mark of the
    desired image (projected exactly from the truth) lands at u = u_min."""
    du = u_min - tr.project(np.eye(3), np.zeros(3))[0][:, 0].min()
    cam = dict(req["camera"], cx=req["camera"]["cx"] + du)
    K = np.array([[cam["fx"], cam["skew"], cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    tr2 = type(tr)(tr.scene, K, tr.X, tr.R, tr.t, tr.normal, tr.d_star)
    out = dict(req, camera=cam)
    out["initial"] = tr2.project(tr.R, tr.t)[0].tolist()
    out["desired"] = tr2.project(np.eye(3), np.zeros(3))[0].tolist()
    return out


def test_goal_mark_very_close_to_the_border_still_plans(req):
    """Regression (review): a desired mark 0.4 px inside the image made the goal fail the
    0.5 px safety check, and the plan ended in a misleading local_minimum."""
    req = _shifted(req, truth_of(load_scene("mixed-1-000")), 0.4)
    p = plan(req)
    assert p.diagnostics.min_border_px >= 0
    assert p.diagnostics.margin_px == pytest.approx(0.2, abs=0.05)
    assert any("narrowed" in w for w in p.warnings)
    np.testing.assert_allclose(p.features[-1], req["desired"])


@pytest.mark.parametrize("where", ["pixel", "fx", "step"])
def test_huge_json_integer_is_invalid_input_not_a_crash(req, where):
    """Regression (review): a 400-digit JSON integer raised OverflowError."""
    huge = 10**400
    if where == "pixel":
        req["initial"][0][0] = huge
        field = "initial[0][0]"
    elif where == "fx":
        req["camera"]["fx"] = huge
        field = "camera.fx"
    else:
        req["step"] = huge
        field = "step"
    _raises(req, InvalidInput, field, ["too large"])


@pytest.mark.parametrize("name", ["mixed-1-000", "paper-like", "hard-2-000"])
def test_four_plane_marks_that_are_not_coplanar(name):
    """Regression (review): 4 marks always fit a homography, so [0, 1, 2, 4] (mark 4 on
    another face) failed with a misleading reconstruction_failed."""
    req = request_of(load_scene(name), plane=[0, 1, 2, 4])
    err = _raises(req, DegenerateConfiguration, "plane", ["not coplanar", "mark 4"])
    tr = truth_of(load_scene(name), plane=[0, 1, 2])
    true_off = abs(tr.X[4] @ tr.normal - tr.d_star) / tr.d_star
    assert f"{100 * true_off:.1f} %" in err.message


def test_margin_is_not_validated_when_visibility_is_off(req):
    req["visibility"] = {"enabled": False, "margin": 400.0}
    assert plan(req).diagnostics.margin_px == 0.0


def test_timeout_stops_planning_with_its_own_reason():
    # a budget over before the first check, whatever the machine's speed (the checks inside
    # the field's walk: tests/test_field_kernel.py)
    req = request_of(load_scene("paper-like"), step=1e-3, max_iterations=100000)
    with pytest.raises(PlanningFailed) as info:
        plan(req, timeout=1e-9)
    assert info.value.reason == "timeout" and "time budget of 1e-09 s" in info.value.message
