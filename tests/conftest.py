"""Shared fixtures: the scenes and their ground truth, computed independently of the planner.

Scenes are read from ``../shared/scenes`` when present (CI), else from the shipped copy.
The truth helpers use scipy's Rotation, never the planner's own rotation code.
"""

from __future__ import annotations

import functools
import json
import math
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "scenes"
SCENE_DIR = SHARED if SHARED.is_dir() and any(SHARED.glob("*.json")) else ROOT / "scenes"
SCENE_FILES = sorted(SCENE_DIR.glob("*.json"))
SCENE_NAMES = [p.stem for p in SCENE_FILES]


def load_scene(name: str) -> dict:
    return json.loads((SCENE_DIR / f"{name}.json").read_text())


@dataclass(frozen=True)
class Truth:
    """Ground truth of a scene for the reference plane through ``plane``."""

    scene: dict
    K: np.ndarray
    X: np.ndarray  # (n, 3) marks in F*, meters
    R: np.ndarray  # *R_i
    t: np.ndarray  # *t_i, meters
    normal: np.ndarray  # n*
    d_star: float  # meters

    @property
    def t_scaled(self) -> np.ndarray:
        return self.t / self.d_star

    @property
    def parallax(self) -> np.ndarray:
        return (self.X @ self.normal - self.d_star) / self.X[:, 2]

    def project(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (n, 2) and depths Z (n,) meters of the true marks from the pose (R, t)."""
        Xc = (self.X - t) @ R
        uvw = Xc @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3], Xc[:, 2]

    def pose_of(self, upsilon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The metric pose of a planned configuration Υ = [t/d*, uθ] (scipy rotation)."""
        ups = np.asarray(upsilon, dtype=float)
        return Rotation.from_rotvec(ups[3:]).as_matrix(), ups[:3] * self.d_star


def truth_of(scene: dict, plane: list[int] | None = None) -> Truth:
    cam = scene["camera"]
    K = np.array([[cam["fx"], cam["skew"], cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    X = np.array(scene["points"], dtype=float)
    idx = scene["plane"] if plane is None else plane
    P = X[idx]
    c = P.mean(axis=0)
    n = np.linalg.svd(P - c)[2][-1]
    d = float(n @ c)
    if d < 0:
        n, d = -n, -d
    pose = scene["initial_pose"]
    return Truth(
        scene, K, X, np.array(pose["R"], dtype=float), np.array(pose["t"], dtype=float), n, d
    )


def request_of(scene: dict, **overrides) -> dict:
    """The planning request of a scene: only the fields a planner may read."""
    req = {k: scene[k] for k in ("camera", "initial", "desired", "plane", "occlusions")}
    req.update(overrides)
    return req


@dataclass(frozen=True)
class PlanSpeeds:
    """In-process plan times on this machine, now: ``slow_s`` of :func:`slow_request` (the
    best of 2) and ``fast_s`` of a quick plan (the median of 5).  The tests of what happens
    at a time budget take their budget and their waits from these, never from a fixed
    number of seconds: a plan's time scales with the machine and its load, their ratio
    (hundreds) does not."""

    fast_s: float
    slow_s: float

    @property
    def budget_s(self) -> float:
        """A budget the slow plan exceeds and the quick one keeps, by the same factor
        (``sqrt(slow / fast)``, about 9 here)."""
        return math.sqrt(self.fast_s * self.slow_s)


def slow_request() -> dict:
    """One of the slowest requests within every limit (``vsplan.scenes.stress``): 256 marks,
    64 occlusion constraints of a 200-vertex polygon (~1 s on this 2-core machine)."""
    from vsplan.scenes.stress import circle_request

    return circle_request(step=1e-3)


def quick_request() -> dict:
    return request_of(load_scene("mixed-1-007"))


@functools.cache
def plan_speeds() -> PlanSpeeds:
    from vsplan.planner import plan

    def took(req: dict) -> float:
        t0 = time.perf_counter()
        plan(req)
        return time.perf_counter() - t0

    took(quick_request())  # loads the compiled code
    fast = float(np.median([took(quick_request()) for _ in range(5)]))
    slow = min(took(slow_request()) for _ in range(2))
    # the property the budget tests rest on: not the machine's speed, the planner's ratio
    # (about 80 here)
    assert slow > 20 * fast, (slow, fast)
    return PlanSpeeds(fast, slow)


@pytest.fixture(params=SCENE_NAMES)
def scene(request) -> dict:
    return load_scene(request.param)


def scene_precision_px(scene: dict) -> float:
    """How far the scene's stored pixels are from the projection of its stored marks.

    The scene files round ``points`` to 1e-6 m and ``R`` to 1e-9, so their ``initial`` and
    ``desired`` agree with the truth only to ~1e-3 px: no planner can match the stored truth
    better than that.
    """
    tr = truth_of(scene)
    pi, _ = tr.project(tr.R, tr.t)
    pd, _ = tr.project(np.eye(3), np.zeros(3))
    return float(max(np.abs(pi - scene["initial"]).max(), np.abs(pd - scene["desired"]).max()))


def exact_scene(scene: dict) -> dict:
    """The scene with its images recomputed exactly from its truth (R orthonormalized, plane
    marks projected onto their least-squares plane).

    Feeding these images to the planner allows checks at 1e-6 px against the truth.
    """
    tr = truth_of(scene)
    U, _, Vt = np.linalg.svd(tr.R)
    R = U @ Vt
    ex = dict(scene)
    ex["initial_pose"] = {"R": R.tolist(), "t": tr.t.tolist()}
    # the stored plane marks are coplanar only to ~5e-7 m (rounding): put them on their plane
    X = tr.X.copy()
    idx = list(scene["plane"])
    X[idx] -= np.outer(X[idx] @ tr.normal - tr.d_star, tr.normal)
    ex["points"] = X.tolist()
    ex_tr = truth_of(ex)
    ex["initial"] = ex_tr.project(R, tr.t)[0].tolist()
    ex["desired"] = ex_tr.project(np.eye(3), np.zeros(3))[0].tolist()
    return ex


def boundary_distance_brute(point: np.ndarray, polygon: np.ndarray, samples: int = 20000) -> float:
    """Unsigned distance of a point to a polygon's boundary by dense sampling of its edges
    (independent of the planner's geometry)."""
    s = np.linspace(0, 1, samples)[:, None]
    edges = [a + s * (b - a) for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True)]
    return float(np.min(np.linalg.norm(np.vstack(edges) - point, axis=1)))


def spline_at(p, factor: int) -> np.ndarray:
    """The plan's spline ``s*(t)`` at ``factor`` points per sample interval (and the last
    sample): (factor (N-1) + 1, n, 2) pixels."""
    t = p.times
    sub = np.linspace(0, 1, factor + 1)[:-1]
    tt = np.concatenate([(t[:-1, None] + sub * np.diff(t)[:, None]).ravel(), t[-1:]])
    return p.timing.features(tt).reshape(len(tt), -1, 2)


def assert_constraints_hold(p, scene: dict, factor: int) -> None:
    """Every sample, and the spline at ``factor`` points per interval, inside the image and
    at least ζ from every occlusion polygon of the scene (the planner's polygon distance,
    itself checked against ``boundary_distance_brute`` in test_barriers)."""
    from vsplan.planner.barriers import OcclusionConstraint, OcclusionGeometry

    W, H = scene["camera"]["width"], scene["camera"]["height"]
    geo = OcclusionGeometry(
        [
            OcclusionConstraint(o["point"], tuple(o["polygon"]), o["min_distance"])
            for o in scene["occlusions"]
        ]
    )
    zeta = np.array([o["min_distance"] for o in scene["occlusions"]])
    for frames in (p.features, spline_at(p, factor)):
        assert frames[..., 0].min() >= 0 and frames[..., 0].max() <= W
        assert frames[..., 1].min() >= 0 and frames[..., 1].max() <= H
        d = geo.distances(frames)
        assert np.all(d >= zeta), (d.min(axis=0), zeta)


# -- a real `vsplan serve` ---------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(
    args: list[str], env: dict[str, str], stderr=subprocess.PIPE, ulimit_kib: int | None = None
) -> tuple[subprocess.Popen, str]:
    """``vsplan serve --port P *args`` on a free loopback port (under ``ulimit -v
    ulimit_kib`` when given), once ``/health`` answers; returns the process and its URL."""
    import httpx

    port = free_port()
    exe = Path(sys.executable).with_name("vsplan")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vsplan.cli"]
    cmd = [*cmd, "serve", "--port", str(port), *args]
    if ulimit_kib is not None:
        cmd = ["bash", "-c", f"ulimit -v {int(ulimit_kib)} && exec {shlex.join(cmd)}"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=stderr)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            err = proc.stderr.read().decode() if proc.stderr else ""
            raise RuntimeError("vsplan serve did not start: " + err)
        time.sleep(0.2)


def stop_serve(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
