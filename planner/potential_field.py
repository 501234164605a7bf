"""Camera path from the modified potential field (§2, §3.4-3.5, eqs. 1, 6-8, 17-22).

The path ``Υ_0 = Υ_i, Υ_1, ..., Υ_N = 0`` follows the transition equation (eq. 1)

    Υ_{k+1} = Υ_k + ε_k F(Υ_k) / ||F(Υ_k)||,   F = F_a + γ F_1s + χ F_2s

with the attractive force ``F_a = -Υ`` (eq. 17) and the repulsive forces of the image
potentials mapped through the modified-force rule (eq. 8): ``F_r = -(∂s/∂Υ)^+ ∇_s V`` with
``∂s/∂Υ = L M`` (pixels).  The image gradients are scaled by the mean focal length so that
the weights γ, χ are dimensionless (``docs/paper-notes.md``).

Guarantees (what this module adds to the paper's rules):

* **No sample violates a constraint.**  Every candidate ``Υ_{k+1}`` is checked (every mark at
  least ``safety_px`` inside the image and in front of the camera; every occlusion distance
  at least ``ζ + safety_px``); an infeasible candidate halves ``ε_k`` (backtracking).
* **The goal is an equilibrium.**  A barrier whose zone of influence would contain the
  initial or the desired image is narrowed to half the clearance there.
* **Escape from local minima** (the paper: "a motion is executed to take out of it by
  favoring the repulsive force").  When the Cartesian field stalls, the attraction is
  switched to a *target-centered* potential -- built with the same modified-force rule (eq. 6)
  on the features ``f = (x_g, y_g, log ρ_g, uθ)`` of the marks' centroid ``g``, the features
  of 2½-D visual servoing -- which pulls the target's image toward the image of the goal
  instead of pulling the camera center straight; the Cartesian attraction is restored as
  soon as the straight segment to the goal is free.  If that stalls too, a short motion
  along the repulsive force with a seeded random tangential component is made before trying
  again.  A plan either reaches ``Υ = 0`` with every sample feasible, or raises
  :class:`PlanningFailed` with reason ``local_minimum`` or ``max_iterations``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import field_kernel as kernel
from .barriers import OcclusionConstraint, OcclusionGeometry, endpoint_clearances
from .camera import Camera
from .cost_model import UNLIMITED, Budget, check_samples
from .errors import PlanningFailed
from .field_kernel import BUDGET_CHECK_EVERY
from .image_trajectories import image_trajectories

#: Sample buffers of the walk start this long and double when full.
INITIAL_SAMPLES = 512
#: Escape directions drawn ahead (more are drawn when the walk uses them up).
DIRECTIONS_AHEAD = 16


@dataclass(frozen=True)
class FieldSettings:
    """Settings of the potential field (defaults documented in ``docs/paper-notes.md``).

    step: ε, the length of a full step in Υ units; max_iterations: bound on steps;
    visibility: V1 on/off; margin: α (pixels); visibility_weight: γ;
    occlusions: the V2 constraints (each with ζ, l, χ); safety_px: the clearance every sample
    keeps from an image limit or from ζ; stall_window: steps without progress that make a
    local minimum; max_escapes: escapes tried before giving up; seed: of the random
    component of the repulsive escape; escape: allow escapes at all; budget: the time budget
    (:class:`~vsplan.planner.cost_model.Budget`), checked every 64 steps; max_samples: the
    most samples the path may have (the response-size cap of the cost model; beyond it
    :class:`~vsplan.planner.errors.TooExpensive`), None for no cap.
    """

    step: float = 0.01
    max_iterations: int = 20000
    visibility: bool = True
    margin: float = 40.0
    visibility_weight: float = 1.0
    occlusions: tuple[OcclusionConstraint, ...] = ()
    safety_px: float = 0.5
    stall_window: int = 40
    max_escapes: int = 12
    seed: int = 0
    escape: bool = True
    budget: Budget = UNLIMITED
    max_samples: int | None = None

    def __post_init__(self) -> None:
        if self.max_samples is not None and self.max_samples < 0:
            raise ValueError(f"max_samples must be None or >= 0, got {self.max_samples}")


@dataclass(frozen=True)
class CameraPath:
    """A feasible discrete camera path and what the camera sees along it.

    path: (N, 6) ``Υ_k`` (``Υ_0 = Υ_i``, ``Υ_{N-1} = 0``); features: (N, n, 2) pixels;
    rho: (N, n) ``Z/d*``; iterations: steps taken; escapes: escape motions made;
    margin: the smallest α actually used (pixels); influences: the l actually used, one per
    occlusion; warnings: zones narrowed because a constraint is nearly active at an end;
    field: the :class:`Field` the path was planned in (its samples' feasibility test, for
    what moves them afterwards), not part of the path's value.
    """

    path: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    iterations: int
    escapes: int
    margin: float
    influences: tuple[float, ...]
    warnings: tuple[str, ...] = ()
    field: Field | None = field(default=None, repr=False, compare=False)


class Field:
    """The potentials of one request (built once per plan), as the arrays of the compiled
    walk (:mod:`.field_kernel`)."""

    #: α per mark and image limit (n, 4), pixels, narrowed at the ends; their largest
    margins: np.ndarray
    margin_max: float
    #: the clearance every sample keeps from an image limit (pixels)
    safety: float
    #: the l actually used, one per occlusion (pixels), as a tuple and an array (K,)
    influences: tuple[float, ...]
    influences_arr: np.ndarray
    #: ζ + the safety clearance, per occlusion (K,) pixels
    zeta_safe: np.ndarray

    def __init__(
        self,
        camera: Camera,
        points: np.ndarray,
        settings: FieldSettings,
        initial_px: np.ndarray,
        goal_px: np.ndarray,
    ) -> None:
        self.cam = camera
        self.P = np.ascontiguousarray(points, dtype=float)
        self.s = settings
        self.occ = settings.occlusions
        self.geo = OcclusionGeometry(self.occ)
        self.scale = 0.5 * (camera.fx + camera.fy)
        self.warnings: list[str] = []
        self._endpoint_zones(np.stack([initial_px, goal_px]))
        self.centroid = self.P.mean(axis=0)
        self.fp = np.zeros(kernel.N_FP)
        self.fp[: kernel.STEP + 1] = [
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            camera.skew,
            camera.width,
            camera.height,
            self.scale,
            1.0 if settings.visibility else 0.0,
            self.margin_max,
            self.safety,
            settings.visibility_weight,
            settings.step,
        ]
        self.fp[kernel.CENTROID : kernel.CENTROID + 3] = self.centroid
        self.fp[kernel.F_GOAL : kernel.F_GOAL + 6] = self._centered_features(np.zeros(6))
        self.f_goal = self.fp[kernel.F_GOAL : kernel.F_GOAL + 6].copy()
        geo = self.geo
        self.occ_arrays = (
            geo.pt,
            geo.ea,
            geo.eb,
            geo.bounds,
            np.ascontiguousarray(geo.zeta, dtype=float).reshape(-1),
            np.asarray(self.influences_arr, dtype=np.float64).reshape(-1),
            np.array([c.weight for c in self.occ], dtype=float),
        )
        self.zeta_safe = np.ascontiguousarray(self.zeta_safe, dtype=np.float64).reshape(-1)
        self.margins = np.ascontiguousarray(self.margins, dtype=np.float64)

    def _endpoint_zones(self, ends: np.ndarray) -> None:
        """Zones of influence and safety clearances that never contain an end of the path.

        ends: (2, n, 2) pixels of the initial and the desired image.  A barrier acting at the
        goal would make it a non-equilibrium (the path would stall short of it), and a safety
        clearance larger than an end's clearance would make that end infeasible; both are
        narrowed, per mark and image limit (V1) or per constraint (V2), to half the clearance
        at the ends.  A constraint already broken at an end raises ``infeasible_endpoint``.
        """
        s = self.s
        self.margins = np.zeros((ends.shape[1], 4))
        self.safety = s.safety_px
        clear, d = endpoint_clearances(
            ends,
            self.cam.width,
            self.cam.height,
            self.occ,
            visibility=s.visibility,
            geometry=self.geo,
        )
        if s.visibility:
            clear_end = clear.min(axis=0)
            self.margins = np.minimum(s.margin, 0.5 * clear_end)
            self.safety = min(s.safety_px, 0.5 * float(clear_end.min()))
            narrowed = sorted(
                {int(j) for j in np.flatnonzero((self.margins < s.margin).any(axis=1))}
            )
            if narrowed:
                nearest = float(clear_end[narrowed].min())
                self.warnings.append(
                    f"marks {narrowed} are closer than twice the visibility margin "
                    f"(2 x {s.margin:g} px) to an image limit in the initial or desired image "
                    f"(the nearest {nearest:.3g} px): their margin was narrowed to half their "
                    "clearance there, so that the barrier does not act at an end (smallest "
                    f"margin {float(self.margins.min()):.3g} px)"
                )
        self.margin_max = float(self.margins.max())
        d_end = d.min(axis=0) if len(self.occ) else np.zeros(0)  # d: (2, K)
        influences, safety = [], []
        for k, c in enumerate(self.occ):
            clearance = float(d_end[k]) - c.min_distance
            influences.append(min(c.influence, 0.5 * clearance))
            safety.append(min(s.safety_px, 0.5 * clearance))
            if influences[-1] < c.influence:
                self.warnings.append(
                    f"occlusion {k}: mark {c.point} is within min_distance + influence of its "
                    f"polygon in the initial or desired image; influence narrowed to "
                    f"{influences[-1]:.3g} px"
                )
        self.influences = tuple(influences)
        self.influences_arr = np.array(influences)
        self.zeta_safe = self.geo.zeta + np.array(safety)

    def feasible_many(self, configurations: np.ndarray) -> np.ndarray:
        """Whether each configuration (M, 6) ``Υ`` passes the test of every sample of the
        walk: (M,) bools (every mark in front of the camera, at least the safety clearance
        inside the image with V1 on and from ζ of every occlusion constraint)."""
        U = np.ascontiguousarray(configurations, dtype=float).reshape(-1, 6)
        out = np.empty(len(U), dtype=np.bool_)
        kernel.feasible_batch(self.P, self.fp, self.occ_arrays, self.zeta_safe, U, out)
        return out

    def _centered_features(self, ups: np.ndarray) -> np.ndarray:
        """``f = (x_g, y_g, log ρ_g, uθ)`` of the marks' centroid ``g`` at ``Υ`` (6,)."""
        f = np.empty(6)
        kernel.centered_features(
            self.fp, self.centroid.reshape(1, 3), _vec6(ups), np.empty((3, 3)), f
        )
        return f

    def centered_jacobian(self, ups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``∂f/∂Υ`` (6, 6) and ``f - f*`` (6,) at ``Υ`` (6,), for the centroid features.

        ``∂f/∂Υ = L_f M`` (eq. 20's ``M``): the rows of ``(x_g, y_g)`` are the point
        interaction matrix of eq. 9 in normalized coordinates (the kernel's
        :func:`~.interaction_matrix.interaction_blocks` in pixels is its oracle in the
        tests), the row of ``log Z_g`` follows from ``dZ/dt``, and ``uθ``'s is ``J_r^-1``.
        """
        J, e = np.empty((6, 6)), np.empty(6)
        kernel.centered_jacobian(self.fp, self.centroid.reshape(1, 3), _vec6(ups), J, e)
        return J, e

    def centered_attraction(self, ups: np.ndarray) -> np.ndarray:
        """``-(∂f/∂Υ)^-1 (f - f*)`` (6,): the modified force (eq. 6) of ``½||f - f*||²``."""
        out = np.empty(6)
        kernel.centered_attraction(self.fp, self.centroid.reshape(1, 3), _vec6(ups), out)
        return out


def _vec6(ups: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(ups, dtype=float).reshape(6)


def field_of(
    camera: Camera, points: np.ndarray, upsilon_initial: np.ndarray, settings: FieldSettings
) -> Field:
    """The field of a path from ``Υ_i`` = ``upsilon_initial`` (6,) to the goal."""
    P = np.asarray(points, dtype=float)
    ends = np.stack([np.asarray(upsilon_initial, dtype=float), np.zeros(6)])
    px, _ = image_trajectories(camera, P, ends)
    return Field(camera, P, settings, px[0], px[1])


def feasible_configurations(
    camera: Camera,
    points: np.ndarray,
    upsilon_initial: np.ndarray,
    settings: FieldSettings,
    configurations: np.ndarray,
    field: Field | None = None,
) -> np.ndarray:
    """Which configurations pass the test every sample of :func:`plan_camera_path` passes.

    configurations: (M, 6) ``Υ``; the other arguments as for :func:`plan_camera_path` (the
    safety clearances depend on the ends of the path); field: :func:`field_of` those
    arguments, when the caller already has it (it is built otherwise).  Returns (M,) bools:
    every mark in front of the camera, at least the safety clearance inside the image (with
    V1 on) and from ζ of every occlusion constraint.  The time budget is checked every
    ``BUDGET_CHECK_EVERY`` configurations.
    """
    fld = (
        field
        if field is not None
        else field_of(camera, points, np.asarray(upsilon_initial, dtype=float), settings)
    )
    U = np.asarray(configurations, dtype=float).reshape(-1, 6)
    out = np.empty(len(U), dtype=bool)
    for lo in range(0, len(U), BUDGET_CHECK_EVERY):
        if lo:
            settings.budget.check("checking configurations")
        out[lo : lo + BUDGET_CHECK_EVERY] = fld.feasible_many(U[lo : lo + BUDGET_CHECK_EVERY])
    return out


def plan_camera_path(
    camera: Camera, points: np.ndarray, upsilon_initial: np.ndarray, settings: FieldSettings
) -> CameraPath:
    """Plan the discrete camera path from ``Υ_i`` to ``Υ* = 0`` (§3.2-3.5).

    camera: intrinsics and image size; points: (n, 3) scaled marks ``X*/d*`` in ``F*``;
    upsilon_initial: (6,) ``Υ_i = [t_i/d*, (uθ)_i]``; settings: :class:`FieldSettings`.
    Returns a :class:`CameraPath` whose every sample is feasible.
    Raises :class:`PlanningFailed` (reason ``local_minimum``, ``max_iterations`` or
    ``infeasible_endpoint``), :class:`~.errors.TooExpensive` beyond ``max_samples``, and
    the budget's ``timeout`` / ``cancelled``.

    Each step (:func:`.field_kernel.walk`): the goal is taken when it is within a full step
    and the segment to it is free; else a step along the force of the current mode (eq. 1),
    halved until its sample is feasible; then the mode follows the progress (the escape).
    """
    ups = np.asarray(upsilon_initial, dtype=float).copy()
    fld = field_of(camera, points, ups, settings)
    n = len(fld.P)
    walk = _Walk(fld, settings, min(INITIAL_SAMPLES, settings.max_iterations + 2))
    walk.U[0] = ups
    walk.fs[kernel.BEST] = math.sqrt(float(ups @ ups))  # the progress metric, Cartesian mode
    if not fld.feasible_many(ups[None, :])[0]:  # only a mark behind the camera can get here
        raise PlanningFailed(
            "the reconstructed initial configuration puts a mark behind the camera",
            reason="infeasible_endpoint",
        )
    walk.PX[:1], walk.RHO[:1] = image_trajectories(camera, fld.P, walk.U[:1])
    while True:
        why = walk.run()
        st = walk.st
        it, escapes = int(st[kernel.IT]), int(st[kernel.ESCAPES])
        if why == kernel.DONE:
            return walk.result()
        if why == kernel.NEED_BUDGET:
            settings.budget.check(
                "potential field", iterations=int(st[kernel.CHECKED]), escapes=escapes
            )
        elif why == kernel.NEED_SPACE:
            walk.grow()
        elif why == kernel.NEED_RANDOM:
            walk.draw()
        elif why == kernel.SAMPLE_CAP:
            count = int(st[kernel.COUNT])
            check_samples(count + 1, n, "the potential field's path", settings.max_samples)
            raise AssertionError("check_samples accepted a path beyond its cap")
        elif why == kernel.LOCAL_MINIMUM:
            raise PlanningFailed(
                f"the potential field is stuck in a local minimum at |Υ| = "
                f"{walk.fs[kernel.FAIL_DIST]:.3f} after {it} steps and {escapes} escapes",
                reason="local_minimum",
                iterations=it,
                escapes=escapes,
            )
        else:
            raise PlanningFailed(
                f"no convergence within max_iterations={settings.max_iterations}",
                reason="max_iterations",
                iterations=it,
                escapes=escapes,
            )


class _Walk:
    """The compiled walk's buffers and state (:func:`.field_kernel.walk`): the samples
    ``U`` (C, 6), ``PX`` (C, n, 2), ``RHO`` (C, n), the integer and float state, and the
    escape's random directions drawn so far (seeded: ``settings.seed``)."""

    def __init__(self, fld: Field, settings: FieldSettings, capacity: int) -> None:
        n = len(fld.P)
        self.fld, self.s = fld, settings
        self.U = np.zeros((capacity, 6))
        self.PX = np.zeros((capacity, n, 2))
        self.RHO = np.zeros((capacity, n))
        self.st = np.zeros(8, dtype=np.int64)
        self.st[kernel.COUNT] = 1
        self.fs = np.zeros(8)
        self.ip = np.array(
            [
                settings.max_iterations,
                -1 if settings.max_samples is None else settings.max_samples,
                settings.stall_window,
                settings.max_escapes,
                1 if settings.escape else 0,
            ],
            dtype=np.int64,
        )
        self.rng = np.random.default_rng(settings.seed)
        self.directions = np.zeros((0, 6))

    def run(self) -> int:
        """The walk until it must return (:func:`.field_kernel.walk`'s reasons)."""
        f = self.fld
        return int(
            kernel.walk(
                f.P,
                f.fp,
                self.ip,
                f.margins,
                f.occ_arrays,
                f.zeta_safe,
                self.directions,
                self.U,
                self.PX,
                self.RHO,
                self.st,
                self.fs,
            )
        )

    def grow(self) -> None:
        """Twice the room for samples."""
        self.U = np.concatenate([self.U, np.zeros_like(self.U)])
        self.PX = np.concatenate([self.PX, np.zeros_like(self.PX)])
        self.RHO = np.concatenate([self.RHO, np.zeros_like(self.RHO)])

    def draw(self) -> None:
        """More escape directions: ``0.5 r / |r|`` with ``r`` standard normal (6,), in the
        order the seeded generator gives them."""
        d = [0.5 * r / np.linalg.norm(r) for r in self.rng.normal(size=(DIRECTIONS_AHEAD, 6))]
        self.directions = np.ascontiguousarray(np.concatenate([self.directions, d]))

    def result(self) -> CameraPath:
        """The path of the samples so far."""
        fld, c = self.fld, int(self.st[kernel.COUNT])
        return CameraPath(
            self.U[:c].copy(),
            self.PX[:c].copy(),
            self.RHO[:c].copy(),
            int(self.st[kernel.IT]),
            int(self.st[kernel.ESCAPES]),
            float(fld.margins.min()) if self.s.visibility else 0.0,
            fld.influences,
            tuple(fld.warnings),
            fld,
        )
