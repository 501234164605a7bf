"""Random but realistic positioning tasks in the scene format (``docs/scene-format.md``).

    vsplan scenes generate --count 200 --seed 1 --out gen/ --kind mixed

The target: eleven marks on three faces, like the paper's (a square face ``P1`` of four marks,
the reference plane; a smaller square ``P2`` of four marks in front of it and to one side; a
triangle ``P3`` of three marks on the other side), each face tilted at random, about half a
meter in front of the desired camera (``F*``, where every 3-D quantity lives).  The desired
camera looks at the target; the initial camera looks at it from elsewhere, at a random
distance, direction and roll about its optical axis.  Every mark is at least
``MIN_CLEARANCE_PX`` inside both images and in front of both cameras.

Kinds:

- ``mixed``: everyday repositioning: initial rotations of 10-90 degrees, a roll of up to
  60 degrees, the initial camera within 55 degrees of the desired viewing direction,
  0.35-0.8 m from the target;
- ``hard``: rotations of 100-170 degrees with a roll of 90-180 degrees about the optical
  axis, viewing directions up to 60 degrees apart;
- ``occlusion``: rotations of 15-120 degrees, directions up to 75 degrees apart, and an
  occlusion constraint that the straight-line camera path breaks.

Every scene carries an occlusion constraint that holds at both ends: a mark of ``P1`` or
``P3`` lying behind the plane of ``P2`` as seen from both cameras must stay ``ζ`` outside
``P2``'s image polygon, which would hide it (``min_distance`` ζ is 60 % of the smaller end
distance, at least 5 px).  Generation is rejection sampling from
``numpy.random.default_rng(seed)``: the same seed gives the same scenes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vsplan.planner.barriers import OcclusionConstraint, border_clearances, occlusion_distances
from vsplan.planner.camera import Camera
from vsplan.planner.scaled_reconstruction import plane_through

from . import GENERATOR_KINDS

KINDS = GENERATOR_KINDS
#: Every mark at least this far inside both images (pixels).
MIN_CLEARANCE_PX = 15.0
#: Poses of the straight-line check (the geodesic from the initial to the desired pose).
LINE_SAMPLES = 60
DEFAULT_CAMERA = {
    "fx": 800.0,
    "fy": 800.0,
    "cx": 320.0,
    "cy": 240.0,
    "skew": 0.0,
    "width": 640,
    "height": 480,
}


@dataclass(frozen=True)
class _Ranges:
    rotation_deg: tuple[float, float]  # angle of *R_i
    roll_deg: tuple[float, float]  # roll of the initial camera about its optical axis
    cone_deg: float  # initial viewing direction within this of the desired
    distance_m: tuple[float, float]  # initial camera to the target's center
    needs_broken_line: bool


_KIND = {
    "mixed": _Ranges((10.0, 90.0), (-60.0, 60.0), 55.0, (0.35, 0.8), False),
    "hard": _Ranges((100.0, 170.0), (90.0, 180.0), 60.0, (0.35, 0.8), False),
    "occlusion": _Ranges((15.0, 120.0), (-60.0, 60.0), 75.0, (0.35, 0.8), True),
}


def _face(
    rng: np.random.Generator, center: np.ndarray, size: float, corners: int, tilt_deg: float
) -> np.ndarray:
    """Marks of a planar face: a square (4) or a triangle (3) of side ``size`` around
    ``center``, tilted by up to ``tilt_deg`` about a random in-plane axis."""
    if corners == 4:
        local = 0.5 * size * np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], float)
    else:
        local = size * np.array([[-0.5, 0.3], [0.2, -0.15], [-0.2, -0.45]], float)
    local = local + rng.normal(scale=0.06 * size, size=local.shape)
    pts = np.column_stack([local, np.zeros(len(local))])
    axis = np.array([*rng.normal(size=2), 0.0])
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(rng.uniform(0, tilt_deg)) * axis).as_matrix()
    return pts @ R.T + center


def _target(rng: np.random.Generator) -> tuple[np.ndarray, dict[str, list[int]]]:
    depth = rng.uniform(0.45, 0.7)
    side = rng.choice([-1.0, 1.0])
    p1 = _face(
        rng,
        np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), depth]),
        rng.uniform(0.11, 0.15),
        4,
        20.0,
    )
    p2 = _face(
        rng,
        np.array(
            [side * rng.uniform(0.10, 0.12), rng.normal(0, 0.015), depth - rng.uniform(0.04, 0.08)]
        ),
        rng.uniform(0.06, 0.08),
        4,
        25.0,
    )
    p3 = _face(
        rng,
        np.array(
            [-side * rng.uniform(0.08, 0.1), rng.normal(0, 0.015), depth + rng.uniform(-0.03, 0.03)]
        ),
        rng.uniform(0.07, 0.09),
        3,
        25.0,
    )
    points = np.vstack([p1, p2, p3])
    return points, {"P1": [0, 1, 2, 3], "P2": [4, 5, 6, 7], "P3": [8, 9, 10]}


def _look_at(center: np.ndarray, position: np.ndarray, roll: float) -> np.ndarray:
    """``*R_c`` of a camera at ``position`` whose optical axis passes through ``center``,
    rolled by ``roll`` (rad) about that axis."""
    z = center - position
    z /= np.linalg.norm(z)
    # image "down" (+y of the camera) along +y of F* when possible
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return R @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()


def _behind(
    points: np.ndarray,
    face: tuple[int, ...],
    candidates: tuple[int, ...],
    cameras: tuple[np.ndarray, ...],
) -> list[int]:
    """The candidate marks on the far side of the plane of ``face`` from every camera
    center (those the face can hide)."""
    n, c = plane_through(points[list(face)])
    sides = [np.sign(n @ (cam - c)) for cam in cameras]
    if len(set(sides)) != 1 or sides[0] == 0:
        return []  # the cameras see the face from different sides
    return [j for j in candidates if np.sign(n @ (points[j] - c)) == -sides[0]]


def _straight_line(
    cam: Camera, points: np.ndarray, R: np.ndarray, t: np.ndarray, occ: list[OcclusionConstraint]
) -> tuple[float, list[float]]:
    """Smallest border clearance and occlusion distances along the straight-line camera
    path (translation linear, rotation slerp) from ``(R, t)`` to the identity."""
    s = np.linspace(0.0, 1.0, LINE_SAMPLES)
    rots = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R, np.eye(3)])))(s).as_matrix()
    border, dmin = np.inf, np.full(len(occ), np.inf)
    for Rk, sk in zip(rots, s, strict=True):
        px, z = cam.project_pose(points, Rk, (1.0 - sk) * t)
        if z.min() <= 0:
            return -np.inf, [-np.inf] * len(occ)
        border = min(border, float(border_clearances(px, cam.width, cam.height).min()))
        if occ:
            dmin = np.minimum(dmin, occlusion_distances(px, occ))
    return border, [float(v) for v in dmin]


@dataclass(frozen=True)
class _Draw:
    """An accepted draw: the target, the initial pose ``(R, t)`` (``*R_c``, ``*t_c``) and its
    rotation angle, both images, the occlusion constraint and the straight line's check."""

    points: np.ndarray
    faces: dict[str, list[int]]
    R: np.ndarray
    t: np.ndarray
    angle_deg: float
    desired: np.ndarray
    initial: np.ndarray
    occlusion: OcclusionConstraint
    line_border: float  # the straight line's smallest border clearance (pixels)
    line_occlusion: float  # and its smallest occlusion distance
    breaks: bool  # the straight line breaks the occlusion constraint


def generate_scene(
    rng: np.random.Generator,
    kind: str,
    name: str,
    camera: dict[str, float] | None = None,
    max_tries: int = 5000,
) -> dict[str, Any]:
    """One scene of ``kind`` (``KINDS``); raises ``RuntimeError`` after ``max_tries``
    rejected draws."""
    if kind not in _KIND:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    ranges = _KIND[kind]
    cam_d = dict(DEFAULT_CAMERA if camera is None else camera)
    cam = Camera.from_dict(cam_d)
    for _ in range(max_tries):
        draw = _draw(rng, cam, ranges)
        if draw is not None:
            return _scene(draw, name, kind, cam_d)
    raise RuntimeError(f"no {kind} scene found in {max_tries} draws")


def _draw(rng: np.random.Generator, cam: Camera, ranges: _Ranges) -> _Draw | None:
    """One draw of a scene of ``ranges``: a target seen well from the desired camera, an
    initial camera that sees it well too, an occlusion constraint that holds at both ends
    and the straight line's check; None when a stage rejects it."""
    points, faces = _target(rng)
    desired = _clear_image(cam, points, np.eye(3), np.zeros(3))
    if desired is None:
        return None
    pose = _initial_pose(rng, ranges, points.mean(axis=0))
    if pose is None:
        return None
    R, position, angle = pose
    initial = _clear_image(cam, points, R, position)
    if initial is None:
        return None
    occlusion = _occlusion(rng, points, position, desired, initial)
    if occlusion is None:
        return None
    border, d_line = _straight_line(cam, points, R, position, [occlusion])
    breaks = d_line[0] < occlusion.min_distance
    if ranges.needs_broken_line and not breaks:
        return None
    return _Draw(
        points, faces, R, position, angle, desired, initial, occlusion, border, d_line[0], breaks
    )


def _clear_image(
    cam: Camera, points: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray | None:
    """The image of ``points`` from the pose ``(R, t)``; None unless every mark is more than
    0.1 m in front of the camera and at least ``MIN_CLEARANCE_PX`` inside the image."""
    px, z = cam.project_pose(points, R, t)
    if z.min() <= 0.1 or border_clearances(px, cam.width, cam.height).min() < MIN_CLEARANCE_PX:
        return None
    return px


def _initial_pose(
    rng: np.random.Generator, ranges: _Ranges, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """``(R, t, angle)`` of an initial camera looking at ``center``: a viewing direction
    within the cone of the desired one, at a distance and a roll of ``ranges``, ``*R_c`` of
    a rotation angle (degrees) in ``ranges``; None when the draw falls outside them."""
    direction = rng.normal(size=3)
    direction[2] = -abs(direction[2]) - 0.3
    direction /= np.linalg.norm(direction)
    if np.degrees(np.arccos(-direction[2])) > ranges.cone_deg:
        return None
    position = center + direction * rng.uniform(*ranges.distance_m)
    R = _look_at(center, position, np.radians(rng.uniform(*ranges.roll_deg)))
    angle = np.degrees(Rotation.from_matrix(R).magnitude())
    if not ranges.rotation_deg[0] <= angle <= ranges.rotation_deg[1]:
        return None
    return R, position, angle


def _occlusion(
    rng: np.random.Generator,
    points: np.ndarray,
    position: np.ndarray,
    desired: np.ndarray,
    initial: np.ndarray,
) -> OcclusionConstraint | None:
    """The occlusion constraint: the face P2 (in front) may hide a mark of P1 or P3 that
    lies behind its plane as seen from both cameras; ζ is 60 % of the smaller distance at
    the ends.  None when no mark lies behind P2 or ζ would be under 5 px."""
    polygon = (4, 5, 6, 7)
    behind = _behind(points, polygon, (0, 1, 2, 3, 8, 9, 10), (np.zeros(3), position))
    if not behind:
        return None
    j = int(rng.choice(behind))
    probe = [OcclusionConstraint(j, polygon, 0.0)]
    d_ends = min(
        float(occlusion_distances(desired, probe)[0]),
        float(occlusion_distances(initial, probe)[0]),
    )
    zeta = round(0.6 * d_ends, 2)
    if zeta < 5.0:
        return None
    return OcclusionConstraint(j, polygon, zeta)


def _scene(draw: _Draw, name: str, kind: str, camera: dict[str, float]) -> dict[str, Any]:
    """The scene (``docs/scene-format.md``) of an accepted draw, with its ground truth."""
    occ = draw.occlusion
    border, d_line = draw.line_border, draw.line_occlusion
    return {
        "name": name,
        "camera": camera,
        "points": draw.points.tolist(),
        "initial_pose": {"R": draw.R.tolist(), "t": draw.t.tolist()},
        "plane": [0, 1, 2, 3],
        "faces": draw.faces,
        "occlusions": [
            {"point": occ.point, "polygon": list(occ.polygon), "min_distance": occ.min_distance}
        ],
        "initial": draw.initial.tolist(),
        "desired": draw.desired.tolist(),
        "truth": {
            "rotation_deg": float(draw.angle_deg),
            "translation_m": float(np.linalg.norm(draw.t)),
            # None (null) when a mark passes behind the camera on the line
            "straight_line_min_border_px": border if np.isfinite(border) else None,
            "straight_line_min_occlusion_px": d_line if np.isfinite(d_line) else None,
            "straight_line_leaves_image": bool(border < 0),
            "straight_line_breaks_occlusion": bool(draw.breaks),
            "generator": {"kind": kind},
        },
    }


def generate(count: int, seed: int, kind: str = "mixed") -> list[dict[str, Any]]:
    """``count`` scenes of ``kind`` from ``seed`` (names ``<kind>-<seed>-<k>``)."""
    if count < 1:
        raise ValueError("count must be >= 1")
    rng = np.random.default_rng(seed)
    return [generate_scene(rng, kind, f"{kind}-{seed}-{k:03d}") for k in range(count)]


def write(scenes: list[dict[str, Any]], out: str | Path) -> list[Path]:
    """Write each scene to ``out/<name>.json``; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in scenes:
        path = out / f"{s['name']}.json"
        path.write_text(json.dumps(s, indent=1, allow_nan=False))
        paths.append(path)
    return paths
