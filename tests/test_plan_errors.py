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
    PlanningError,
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
    assert "4" in err.message or "marks" in err.message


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


def test_max_iterations_reached_is_a_planning_failure(req):
    req["max_iterations"] = 10
    err = _raises(req, PlanningFailed)
    assert err.reason == "max_iterations"
    assert err.to_dict()["reason"] == "max_iterations"


def test_local_minimum_without_escape_is_reported_not_returned():
    tr = truth_of(load_scene("paper-like"))
    from vsplan.planner.barriers import OcclusionConstraint
    from vsplan.planner.parameterization import upsilon_from_pose

    occ = tuple(OcclusionConstraint(o["point"], tuple(o["polygon"]), o["min_distance"])
                for o in tr.scene["occlusions"])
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
    with pytest.raises(PlanningError) as info:
        plan(req)
    assert isinstance(info.value, ReconstructionFailed | DegenerateConfiguration)
