"""Requests at the limits of the cost model (``docs/service.md``), for the reliability tests
and ``bench/service_limits.py``: each is within every documented limit of the request
(size, marks, occlusions) and is among the most expensive a client can send.

    circle_request(step)             256 marks, 64 occlusions of a 200-vertex polygon
    repeated_occlusions(name, step)  a shipped scene with its occlusions repeated 64 times
    refine_request(n, edges)         a planar target of n marks and an NLP of n + 2 edges
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vsplan.planner.camera import Camera

from . import load, planner_view

_F, _W, _H = 800.0, 640.0, 480.0


def _camera() -> dict[str, float]:
    return {"fx": _F, "fy": _F, "cx": _W / 2, "cy": _H / 2, "width": _W, "height": _H}


def _image(X: np.ndarray, R: np.ndarray, t: np.ndarray) -> list[list[float]]:
    """Pixels (n, 2) of the marks ``X`` (n, 3) in F*, meters, seen from the pose (R, t)."""
    return Camera.from_dict(_camera()).project_pose(X, R, t)[0].tolist()


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def circle_request(
    step: float, n_circle: int = 200, n_other: int = 56, occlusions: int = 64
) -> dict[str, Any]:
    """256 marks: ``n_circle`` on a circle of radius 0.12 m at z = 1 m and ``n_other`` just
    outside it (z 0.95-1.05 m); ``occlusions`` constraints whose polygon is the whole
    circle (ζ = 1 px); a 0.12 rad rotation about the optical axis and a small translation
    between the images.  Once drove a worker to 23.7 GB at step 1e-4."""
    rng = np.random.default_rng(0)
    th = np.linspace(0, 2 * np.pi, n_circle, endpoint=False)
    circle = np.c_[0.12 * np.cos(th), 0.12 * np.sin(th), np.ones(n_circle)]
    ang, rad = rng.uniform(0, 2 * np.pi, n_other), rng.uniform(0.15, 0.18, n_other)
    others = np.c_[rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0.95, 1.05, n_other)]
    X = np.vstack([circle, others])
    occ = [
        {"point": n_circle + k % n_other, "polygon": list(range(n_circle)), "min_distance": 1.0}
        for k in range(occlusions)
    ]
    return {
        "camera": _camera(),
        "initial": _image(X, _rot_z(0.12), np.array([0.02, 0.01, -0.05])),
        "desired": _image(X, np.eye(3), np.zeros(3)),
        "occlusions": occ,
        "step": step,
        "max_iterations": 100_000,
    }


def repeated_occlusions(name: str, step: float, copies: int = 64) -> dict[str, Any]:
    """The shipped scene ``name`` with its occlusion constraints repeated to ``copies``."""
    scene = planner_view(load(name))
    occ = scene["occlusions"]
    return scene | {
        "occlusions": (occ * (copies // max(1, len(occ))))[:copies],
        "step": step,
        "max_iterations": 100_000,
    }


def refine_request(n: int, edges: int = 0) -> dict[str, Any]:
    """A refine request of ``n`` marks on a plane (a grid at z = 1 m) and occlusion
    constraints totalling about ``edges`` polygon edges (squares of 4 marks): an NLP of
    size about ``n + 2 edges``."""
    side = int(np.ceil(np.sqrt(n)))
    g = np.linspace(-0.15, 0.15, side)
    X = np.array([[x, y, 1.0] for y in g for x in g][:n])
    occ = []
    for k in range(edges // 4):
        base = (k * 2) % max(1, side - 1)
        sq = [base, base + 1, base + 1 + side, base + side]
        if max(sq) < n:
            occ.append(
                {
                    "point": (sq[2] + 3) % n if (sq[2] + 3) % n not in sq else 0,
                    "polygon": sq,
                    "min_distance": 0.0,
                }
            )
    return {
        "camera": _camera(),
        "initial": _image(X, _rot_z(0.3), np.array([0.03, 0.02, -0.1])),
        "desired": _image(X, np.eye(3), np.zeros(3)),
        "plane": list(range(n)),
        "occlusions": occ,
        "refine": True,
    }
