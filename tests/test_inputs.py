"""Inputs the way the ecosystem holds them: ViSP's normalized coordinates (``coordinates:
normalized``), OpenCV's 3x3 K (``Camera.from_K``), integer image sizes, and the hints a
refused request carries when it looks like a known mistake (normalized coordinates sent as
pixels, (row, column) pairs)."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.planner import plan
from vsplan.planner.camera import Camera
from vsplan.planner.errors import InvalidInput
from vsplan.planner.request import PlanRequest

from conftest import load_scene, request_of


def _paper() -> dict:
    return request_of(load_scene("paper-like"))


def test_normalized_coordinates_plan_as_their_pixels():
    req = _paper()
    cam = req["camera"]
    K = np.array([[cam["fx"], cam["skew"], cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])

    def normalized(px):  # K^-1 [u, v, 1], written out here (not the planner's)
        h = np.linalg.solve(K, np.column_stack([px, np.ones(len(px))]).T).T
        return (h[:, :2] / h[:, 2:]).tolist()

    norm = dict(req, initial=normalized(req["initial"]), desired=normalized(req["desired"]))
    a = plan(dict(norm, coordinates="normalized"))
    b = plan(req)
    assert a.features.shape == b.features.shape
    np.testing.assert_allclose(a.features, b.features, atol=1e-6)
    np.testing.assert_allclose(a.features[0], req["initial"], atol=1e-9)  # pixels back out


def test_normalized_coordinates_sent_as_pixels_get_a_hint():
    req = _paper()
    cam = Camera.from_dict(req["camera"])
    norm = cam.normalize(np.array(req["initial"])).tolist()
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(dict(req, initial=norm))
    msg = info.value.message
    assert info.value.details["field"] == "initial[0]"
    assert "normalized coordinates" in msg and '"coordinates": "normalized"' in msg


def test_row_column_pairs_get_a_hint():
    req = _paper()
    bad = [list(p) for p in req["initial"]]
    bad[0] = [100.0, 600.0]  # v = 600 is below a 480-row image; [600, 100] is inside
    swapped = np.array(bad)[:, ::-1]
    assert swapped[:, 0].max() <= 640 and swapped[:, 1].max() <= 480  # the premise
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(dict(req, initial=bad))
    assert "with u and v swapped" in info.value.message
    assert "vpImagePoint" in info.value.message


@pytest.mark.parametrize("near_miss", [[-3.0, 200.0], [200.0, 483.0]])
def test_a_mark_just_outside_gets_no_hint(near_miss):
    """Regression: 3 px below a landscape image, the swap fitted and the hint said (row,
    column)."""
    req = _paper()
    bad = [list(p) for p in req["initial"]]
    bad[0] = near_miss
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(dict(req, initial=bad))
    assert "swapped" not in info.value.message and "normalized" not in info.value.message


def test_normalized_coordinates_with_skew_and_their_errors():
    """The conversion with a skewed camera (u = fx x + skew y + cx) against K written out;
    an error on converted marks says they were converted."""
    req = _paper()
    req["camera"] = dict(req["camera"], skew=12.5)
    c = req["camera"]
    K = np.array([[c["fx"], c["skew"], c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])

    def normalized(px):
        h = np.linalg.solve(K, np.column_stack([px, np.ones(len(px))]).T).T
        return (h[:, :2] / h[:, 2:]).tolist()

    norm = dict(
        req,
        initial=normalized(req["initial"]),
        desired=normalized(req["desired"]),
        coordinates="normalized",
    )
    got = PlanRequest.from_dict(norm)
    np.testing.assert_allclose(got.initial, req["initial"], atol=1e-9)
    np.testing.assert_allclose(got.desired, req["desired"], atol=1e-9)
    far = dict(norm, initial=[[-0.5, 0.0], *norm["initial"][1:]])
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(far)
    assert info.value.details["field"] == "initial[0]"
    assert 'converted with the camera from the request\'s "coordinates": "normalized"' in (
        info.value.message
    )


@pytest.mark.parametrize("value", ["degrees", 1, None, ["pixels"]])
def test_unknown_coordinates_are_refused(value):
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(dict(_paper(), coordinates=value))
    assert info.value.details["field"] == "coordinates"


@pytest.mark.parametrize("name, size", [("width", 640), ("height", 480)])
def test_image_sizes_are_whole_pixels(name, size):
    req = _paper()
    with pytest.raises(InvalidInput) as info:
        PlanRequest.from_dict(dict(req, camera=dict(req["camera"], **{name: size + 0.5})))
    assert info.value.details["field"] == f"camera.{name}"
    ok = PlanRequest.from_dict(dict(req, camera=dict(req["camera"], **{name: float(size)})))
    assert getattr(ok.camera, name) == size


def test_camera_from_K_round_trips_and_refuses_what_is_not_an_intrinsic_matrix():
    cam = Camera(fx=800.0, fy=810.0, cx=320.5, cy=240.25, width=640, height=480, skew=1.5)
    assert Camera.from_K(cam.K, 640, 480) == cam
    assert Camera.from_K(cam.K.tolist(), 640, 480) == cam
    for K in (
        np.eye(2),
        [[800, 0, 320], [0, 800, 240], [0, 0, 2]],  # scaled
        [[800, 0, 320], [1, 800, 240], [0, 0, 1]],
        [[800, 0, float("nan")], [0, 800, 240], [0, 0, 1]],
        "K",
    ):
        with pytest.raises(InvalidInput):
            Camera.from_K(K, 640, 480)
    with pytest.raises(InvalidInput) as info:  # the camera's own checks
        Camera.from_K([[0.008, 0, 320], [0, 0.008, 240], [0, 0, 1]], 640, 480)
    assert "pixels" in info.value.message and info.value.details["field"] == "camera.fx"


def test_margin_warning_says_what_happened():
    """Regression: the warning said 'closer than the margin 40 px' of marks 50 px from a
    limit; the margin is narrowed when a mark is closer than twice the margin."""
    from vsplan.planner.barriers import border_clearances

    req = _paper()
    p = plan(req)
    (w,) = [w for w in p.warnings if "visibility margin" in w]
    ends = np.stack([req["initial"], req["desired"]])
    clear = border_clearances(ends, 640, 480).min(axis=0)  # (n, 4) the ends' clearances
    narrowed = sorted({int(j) for j in np.flatnonzero((clear < 80.0).any(axis=1))})
    assert f"marks {narrowed} are closer than twice the visibility margin (2 x 40 px)" in w
    assert f"(the nearest {clear[narrowed].min():.3g} px)" in w
    assert clear[narrowed].min() > 40.0  # the old wording was false for this scene
