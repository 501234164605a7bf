"""The potential field's walk in numpy: the slow reference of ``vsplan.planner.field_kernel``.

The same rules as the compiled walk (described in ``vsplan.planner.potential_field``),
written with the kernel's numpy functions one configuration at a time;
``tests/test_field_kernel.py`` requires the two to give the same paths bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vsplan.planner.barriers import (
    visibility_potential,
)
from vsplan.planner.camera import Camera
from vsplan.planner.cost_model import check_samples
from vsplan.planner.errors import PlanningFailed
from vsplan.planner.image_trajectories import camera_frame_points
from vsplan.planner.interaction_matrix import feature_jacobian
from vsplan.planner.parameterization import (
    right_jacobian_inverse,
    rotation_from_utheta,
    velocity_jacobian,
)
from vsplan.planner.potential_field import CameraPath, FieldSettings
from vsplan.planner.potential_field import Field as planner_field

CARTESIAN, CENTERED, REPULSE = "cartesian", "centered", "repulse"
#: The time budget is checked every this many steps (and configurations checked).
BUDGET_CHECK_EVERY = 64
#: Backtracking halves an infeasible step down to ε over this before giving up the step.
BACKTRACK_DIVISOR = 256
#: A step counts as progress when the progress metric falls by this fraction of ε.
PROGRESS_FRACTION = 0.25
#: In the centered mode, every this many steps the field tries the straight segment to the
#: goal (back to the Cartesian mode when it is free).
LINE_CHECK_EVERY = 5


_NO_OCC = np.zeros(0)


@dataclass(frozen=True)
class _State:
    """One evaluated configuration: Υ (6,), pixels (n, 2), ρ (n,), smallest border
    clearance (pixels), occlusion distances (K,), and what the forces reuse."""

    ups: np.ndarray
    px: np.ndarray
    rho: np.ndarray
    border: float
    occ_d: np.ndarray
    R: np.ndarray  # *R_c (3, 3)
    xn: np.ndarray  # normalized image coordinates (n, 2)


class Field:
    """The potentials of one request: the planner's set-up (its ``Field``: the zones
    narrowed at the ends, the occlusion geometry), the walk's functions in numpy."""

    def __init__(self, z: planner_field) -> None:
        self.cam, self.P, self.s, self.occ, self.geo = z.cam, z.P, z.s, z.occ, z.geo
        self.scale, self.warnings, self.centroid = z.scale, list(z.warnings), z.centroid
        self.margins, self.margin_max, self.safety = z.margins, z.margin_max, z.safety
        self.influences, self.influences_arr = z.influences, z.influences_arr
        self.zeta_safe = z.zeta_safe
        self.f_goal = self._centered_features(np.zeros(6))

    # -- geometry ----------------------------------------------------------------------
    def evaluate(self, ups: np.ndarray) -> _State:
        """Pixels, depth ratios and clearances of the configuration ``ups``."""
        R = rotation_from_utheta(ups[3:])
        Xc = camera_frame_points(self.P, ups, R)
        px, rho, xn = self.cam.project_normalized(Xc)
        lo, hi = px.min(axis=0), px.max(axis=0)
        # = border_clearances(px, W, H).min(), without the (n, 4) array (hot loop)
        border = min(lo[0], lo[1], self.cam.width - hi[0], self.cam.height - hi[1])
        occ_d = self.geo.distances(px) if self.occ else _NO_OCC
        return _State(ups, px, rho, border, occ_d, R, xn)

    def feasible(self, st: _State) -> bool:
        """Every mark in front of the camera, in the image and clear of every polygon."""
        if not (st.rho.min() > 1e-9 and math.isfinite(st.border)):
            return False
        if self.s.visibility and st.border < self.safety:
            return False
        return not (self.occ and bool((st.occ_d < self.zeta_safe).any()))

    def segment_free(
        self, a: np.ndarray, b: np.ndarray, samples: int = 16, clear: bool = False
    ) -> bool:
        """Is the straight segment from ``a`` to ``b`` (Υ) feasible at ``samples`` points --
        and, with ``clear``, outside every barrier's zone of influence there too?"""
        # coarse to fine, so that a blocked segment is rejected after few evaluations
        lams = np.linspace(0.0, 1.0, samples + 1)[1:]
        for lam in np.concatenate([lams[1::2], lams[0::2]]):
            st = self.evaluate((1.0 - lam) * a + lam * b)
            if not self.feasible(st) or (clear and self.image_gradient(st) is not None):
                return False
        return True

    # -- forces ------------------------------------------------------------------------
    def image_gradient(self, st: _State) -> np.ndarray | None:
        """γ ∇V1 + Σ χ ∇V2 (n, 2), dimensionless; ``None`` when no barrier is active."""
        g = None
        if self.s.visibility and st.border < self.margin_max:
            _, g1 = visibility_potential(st.px, self.cam.width, self.cam.height, self.margins)
            g = self.s.visibility_weight * g1
        if self.occ and bool((st.occ_d - self.geo.zeta < self.influences_arr).any()):
            _, g2, _ = self.geo.potential(st.px, self.influences, st.occ_d)
            g = g2 if g is None else g + g2
        return g

    def repulsive_force(self, st: _State) -> np.ndarray:
        """``-(∂s/∂Υ)^+ f ∇_s V`` (6,), eq. 8 (``f``: mean focal length, pixels)."""
        g = self.image_gradient(st)
        if g is None:
            return np.zeros(6)
        J = feature_jacobian(self.cam, st.px, st.rho, st.ups, st.xn, st.R)
        # (∂s/∂Υ)^+ g through the 6x6 normal equations (J has full column rank for n >= 3
        # marks in general position); lstsq only as a fallback
        try:
            return -np.linalg.solve(J.T @ J, J.T @ (self.scale * g.ravel()))
        except np.linalg.LinAlgError:
            return -np.linalg.lstsq(J, self.scale * g.ravel(), rcond=None)[0]

    def _centered_features(self, ups: np.ndarray) -> np.ndarray:
        """``f = (x_g, y_g, log ρ_g, uθ)`` of the marks' centroid ``g`` at ``Υ`` (6,).

        The logarithm is libm's (``math.log``), the compiled kernel's: numpy's own loop (its
        AVX-512 one, on a CPU that has it) differs from libm in the last bit for ~0.1 % of
        arguments, and the walk is sensitive to the last bit."""
        gc = camera_frame_points(self.centroid[None, :], ups)[0]
        return np.array([gc[0] / gc[2], gc[1] / gc[2], math.log(gc[2]), *ups[3:]])

    def centered_jacobian(self, ups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``∂f/∂Υ`` (6, 6) and ``f - f*`` (6,) at ``Υ`` (6,), for the centroid features.

        ``∂f/∂Υ = L_f M`` (eq. 20's ``M``, :func:`velocity_jacobian`): the rows of
        ``(x_g, y_g)`` are the point interaction matrix of eq. 9 in normalized coordinates
        (the kernel's :func:`interaction_blocks` in pixels is its oracle in the tests; it is
        written out here because the field's path is sensitive to the last bit of it), the
        row of ``log Z_g`` follows from ``dZ/dt``, and ``uθ``'s is ``J_r^-1``.
        """
        gc = camera_frame_points(self.centroid[None, :], ups)[0]
        x, y, Z = gc[0] / gc[2], gc[1] / gc[2], gc[2]
        Lf = np.zeros((6, 6))
        Lf[0] = [-1 / Z, 0, x / Z, x * y, -(1 + x * x), y]
        Lf[1] = [0, -1 / Z, y / Z, 1 + y * y, -x * y, -x]
        Lf[2] = [0, 0, -1 / Z, -y, x, 0]
        Lf[3:, 3:] = right_jacobian_inverse(ups[3:])
        e = np.array([x, y, math.log(Z), *ups[3:]]) - self.f_goal
        return Lf @ velocity_jacobian(ups), e

    def centered_attraction(self, ups: np.ndarray) -> np.ndarray:
        """``-(∂f/∂Υ)^-1 (f - f*)`` (6,): the modified force (eq. 6) of ``½||f - f*||²``."""
        J, e = self.centered_jacobian(ups)
        return -np.linalg.solve(J, e)


def field_of(
    camera: Camera, points: np.ndarray, upsilon_initial: np.ndarray, settings: FieldSettings
) -> Field:
    px0, _ = camera.project(camera_frame_points(points, upsilon_initial))
    pxg, _ = camera.project(camera_frame_points(points, np.zeros(6)))
    return Field(planner_field(camera, points, settings, px0, pxg))


def plan_camera_path(
    camera: Camera, points: np.ndarray, upsilon_initial: np.ndarray, settings: FieldSettings
) -> CameraPath:
    """``vsplan.planner.potential_field.plan_camera_path``, one numpy step at a time
    (:class:`_Descent`)."""
    ups = np.asarray(upsilon_initial, dtype=float).copy()
    fld = field_of(camera, points, ups, settings)
    st = fld.evaluate(ups)
    if not fld.feasible(st):  # only a mark behind the camera can get here
        raise PlanningFailed(
            "the reconstructed initial configuration puts a mark behind the camera",
            reason="infeasible_endpoint",
        )
    walk = _Descent(fld, settings, st)
    it = 0
    while it < settings.max_iterations:
        it += 1
        walk.check_limits(it, len(points))
        ups = walk.st.ups
        dist = math.sqrt(float(ups @ ups))
        if dist <= settings.step and fld.segment_free(ups, walk.zero, 4):
            walk.states.append(fld.evaluate(walk.zero))
            return walk.result(it)
        stalled = not walk.step(walk.direction(dist), dist)
        walk.next_mode(it, stalled, dist)
    raise PlanningFailed(
        f"no convergence within max_iterations={settings.max_iterations}",
        reason="max_iterations",
        iterations=it,
        escapes=walk.escapes,
    )


class _Descent:
    """The field's walk to the goal (eq. 1): the samples so far (``states``, the last one
    ``st``), the attraction mode (``CARTESIAN``, ``CENTERED`` or ``REPULSE``), the escapes
    made, and the best progress and when it was made (the stall test)."""

    def __init__(self, fld: Field, settings: FieldSettings, start: _State) -> None:
        self.fld = fld
        self.s = settings
        self.rng = np.random.default_rng(settings.seed)
        self.states = [start]
        self.mode = CARTESIAN
        self.escapes = 0
        self.repulse_left = 0
        self.repulse_dir = np.zeros(6)
        self.zero = np.zeros(6)
        self.best, self.best_it = self.progress_metric(), 0

    @property
    def st(self) -> _State:
        """The last sample of the path."""
        return self.states[-1]

    def progress_metric(self) -> float:
        """``|f - f*|`` in the centered mode, ``|Υ|`` otherwise."""
        st = self.st
        if self.mode == CENTERED:
            return float(np.linalg.norm(self.fld._centered_features(st.ups) - self.fld.f_goal))
        return math.sqrt(float(st.ups @ st.ups))

    def result(self, it: int) -> CameraPath:
        """The path of the samples so far, after ``it`` steps."""
        fld = self.fld
        return CameraPath(
            np.array([s.ups for s in self.states]),
            np.array([s.px for s in self.states]),
            np.array([s.rho for s in self.states]),
            it,
            self.escapes,
            float(fld.margins.min()) if self.s.visibility else 0.0,
            fld.influences,
            tuple(fld.warnings),
        )

    def check_limits(self, it: int, marks: int) -> None:
        """The time budget (every ``BUDGET_CHECK_EVERY`` steps) and the cap on the samples
        (this step adds one, a sample or the goal)."""
        s = self.s
        if it % BUDGET_CHECK_EVERY == 0:
            s.budget.check("potential field", iterations=it, escapes=self.escapes)
        if s.max_samples is not None and len(self.states) >= s.max_samples:
            # this step adds a sample (a sample or the goal): one more than the cap allows
            check_samples(len(self.states) + 1, marks, "the potential field's path", s.max_samples)

    def direction(self, dist: float) -> np.ndarray:
        """The unit direction (6,) of the force of the current mode at the last sample,
        ``dist = |Υ|`` away from the goal: ``F = F_a + F_r`` with the Cartesian attraction
        ``-Υ`` (eq. 17) or the centered one scaled to ``|Υ|``; along the escape direction
        plus the repulsion (at most 1) in the repulsive mode; ``-Υ`` when ``F`` vanishes."""
        st, ups = self.st, self.st.ups
        Fr = self.fld.repulsive_force(st)
        if self.mode == CARTESIAN:
            F = -ups + Fr
        elif self.mode == CENTERED:
            Fa = self.fld.centered_attraction(ups)
            Fa *= dist / max(float(np.linalg.norm(Fa)), 1e-12)  # same magnitude as -Υ
            F = Fa + Fr
        else:
            F = self.repulse_dir + Fr / max(1.0, float(np.linalg.norm(Fr)))
        nF = math.sqrt(float(F @ F))
        if not np.isfinite(nF) or nF < 1e-12:
            F, nF = -ups, dist
        return F / nF

    def step(self, direction: np.ndarray, dist: float) -> bool:
        """A step ``ε_k = min(ε, |Υ|)`` along ``direction``, halved until its sample is
        feasible (backtracking: never an infeasible sample), down to ``ε /
        BACKTRACK_DIVISOR``; whether a sample was added."""
        eps = self.s.step
        ups = self.st.ups
        step = min(eps, dist)
        cand = self.fld.evaluate(ups + step * direction)
        while not self.fld.feasible(cand):
            step *= 0.5
            if step < eps / BACKTRACK_DIVISOR:
                return False
            cand = self.fld.evaluate(ups + step * direction)
        self.states.append(cand)
        return True

    def next_mode(self, it: int, stalled: bool, dist: float) -> None:
        """The mode after step ``it``: the repulsive motion runs its course (or stalls)
        back to the centered mode; no progress within ``stall_window`` steps is a stall; the
        centered mode returns to the Cartesian one when the segment to the goal is free; a
        stall escapes (:meth:`escape`)."""
        if self.mode == REPULSE:
            self.repulse_left -= 1
            if self.repulse_left <= 0 or stalled:
                self.switch(CENTERED, it)
            return
        metric = self.progress_metric()
        if metric < self.best - PROGRESS_FRACTION * self.s.step:
            self.best, self.best_it = metric, it
        elif it - self.best_it > self.s.stall_window:
            stalled = True
        if (
            self.mode == CENTERED
            and it % LINE_CHECK_EVERY == 0
            and self.fld.segment_free(self.st.ups, self.zero, clear=True)
        ):
            self.switch(CARTESIAN, it)
            return
        if stalled:
            self.escape(it, dist)

    def switch(self, mode: str, it: int) -> None:
        """Into ``mode`` at step ``it``, its progress measured from here."""
        self.mode = mode
        self.best, self.best_it = self.progress_metric(), it

    def escape(self, it: int, dist: float) -> None:
        """Out of a local minimum at ``dist = |Υ|``: from the Cartesian mode to the centered
        one, from the centered one a repulsive motion of ``stall_window // 2`` steps along a
        seeded random direction; :class:`PlanningFailed` (``local_minimum``) when escapes
        are off or used up."""
        s = self.s
        if not s.escape or self.escapes >= s.max_escapes:
            raise PlanningFailed(
                f"the potential field is stuck in a local minimum at |Υ| = {dist:.3f} after "
                f"{it} steps and {self.escapes} escapes",
                reason="local_minimum",
                iterations=it,
                escapes=self.escapes,
            )
        self.escapes += 1
        if self.mode == CARTESIAN:
            self.mode = CENTERED
        else:
            self.mode = REPULSE
            self.repulse_left = s.stall_window // 2
            r = self.rng.normal(size=6)
            self.repulse_dir = 0.5 * r / np.linalg.norm(r)
        self.best, self.best_it = self.progress_metric(), it
