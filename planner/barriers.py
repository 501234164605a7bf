"""Repulsive potentials in the image (§3.5): visibility V1 (eq. 18) and self-occlusion V2
(eq. 22), with their gradients with respect to the pixels.

The printed eq. 18 divides by the image limits ``u_m, v_m`` (0 for a usual image) and its
normalizing factor ``v_1s`` is a product over all marks of degree 4n.  We implement what the
text requires of both potentials instead (``docs/paper-notes.md``): a sum, over every mark
and every constraint, of the one-dimensional barrier profile

    ψ_w(δ) = (w - δ)² / δ   for 0 < δ < w,      0 for δ >= w,      +∞ for δ <= 0,

where ``δ`` is the clearance in pixels (distance to an image limit minus 0, or distance to
the polygon minus ζ) and ``w`` the width of the zone of influence (``α`` for V1, ``l`` for
V2).  ``ψ`` is zero while the clearance is at least ``w``, continuously differentiable
everywhere it is finite (``ψ'(w) = 0``), decreasing, and infinite at the constraint.
Both potentials are in pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import PlanningFailed
from .jit import njit


@dataclass(frozen=True)
class OcclusionConstraint:
    """Self-occlusion constraint (eq. 21): mark ``point`` keeps at least ``min_distance`` (ζ,
    pixels) outside the image polygon of the marks ``polygon`` (in that order).

    influence: the width ``l`` (pixels) of the zone ``ζ <= d < ζ + l`` where V2 acts;
    weight: ``χ`` (dimensionless).
    """

    point: int
    polygon: tuple[int, ...]
    min_distance: float
    influence: float = 20.0
    weight: float = 1.0


def barrier_profile(delta: np.ndarray, width: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``ψ_w(δ)`` and ``dψ/dδ`` elementwise; delta (...,) pixels, width > 0 pixels (a scalar or
    an array broadcasting against ``delta``).

    Returns ``(psi, dpsi)`` of the shape of ``delta``; ``+inf`` / ``-inf`` where ``δ <= 0``.
    """
    d = np.asarray(delta, dtype=float)
    # clearances beyond the zone are replaced by the width itself, where ψ = ψ' = 0
    c = np.minimum(d, width)
    with np.errstate(divide="ignore", invalid="ignore"):
        psi = np.where(c > 0, (width - c) ** 2 / c, np.inf)
        dpsi = np.where(c > 0, 1.0 - (width / c) ** 2, -np.inf)
    return psi, dpsi


def border_clearances(pixels: np.ndarray, width: float, height: float) -> np.ndarray:
    """Distances (pixels) of each mark to the four image limits ``u=0, u=W, v=0, v=H``.

    pixels: (..., 2).  Returns (..., 4): ``[u, W - u, v, H - v]``; negative outside.
    """
    p = np.asarray(pixels, dtype=float)
    u, v = p[..., 0], p[..., 1]
    return np.stack([u, width - u, v, height - v], axis=-1)


#: A mark closer than this (pixels) to an image limit at an end of the path lies on it: the
#: visibility barrier is infinite there.
ON_LIMIT_PX = 1e-6


def endpoint_clearances(
    ends: np.ndarray,
    width: float,
    height: float,
    constraints: Sequence[OcclusionConstraint],
    *,
    visibility: bool = True,
    geometry: OcclusionGeometry | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The clearances of the path's two ends, refused where a barrier is infinite.

    ends: (2, n, 2) pixels of the initial and the desired image; visibility: whether the
    visibility barrier acts; geometry: ``OcclusionGeometry(constraints)`` if already built.
    Returns the border clearances (2, n, 4) (zeros when ``visibility`` is off) and the
    signed occlusion distances (2, K) pixels.  Raises ``PlanningFailed`` (reason
    ``infeasible_endpoint``) for a mark within :data:`ON_LIMIT_PX` of an image limit, or a
    constrained mark at or below its ``min_distance`` from its polygon (V2 infinite), in
    either image.
    """
    which = ("initial", "desired")
    E = np.asarray(ends, dtype=float)
    clear = np.zeros(E.shape[:2] + (4,))
    if visibility:
        clear = border_clearances(E, width, height)
        if float(clear.min()) < ON_LIMIT_PX:
            e, j, _ = np.unravel_index(int(np.argmin(clear)), clear.shape)
            raise PlanningFailed(
                f"mark {j} lies on the image limit (within {ON_LIMIT_PX:g} px) in the "
                f"{which[e]} image, where the visibility barrier is infinite",
                reason="infeasible_endpoint",
            )
    geo = geometry if geometry is not None else OcclusionGeometry(constraints)
    d = geo.distances(E) if len(constraints) else np.zeros((len(E), 0))
    for k, c in enumerate(constraints):
        if float(d[:, k].min()) - c.min_distance <= 0.0:
            worst = int(np.argmin(d[:, k]))
            raise PlanningFailed(
                f"mark {c.point} is {float(d[worst, k]):.3g} px from polygon "
                f"{list(c.polygon)} in the {which[worst]} image, not more than "
                f"min_distance={c.min_distance:g} px",
                reason="infeasible_endpoint",
            )
    return clear, d


def visibility_potential(
    pixels: np.ndarray, width: float, height: float, margin: float | np.ndarray
) -> tuple[float, np.ndarray]:
    """V1 and its gradient (§3.5.1, eq. 18 as its text defines it).

    pixels: (n, 2); width, height: image size (pixels); margin: ``α`` (pixels), a scalar or
    one per mark and image limit, (n, 4) in the order of :func:`border_clearances`.
    Returns ``(V1 [pixels], dV1/ds (n, 2) [dimensionless])``.  ``V1 = 0`` while every mark is
    at least ``α`` inside the image; ``+inf`` once a mark reaches an image limit.
    """
    clear = border_clearances(pixels, width, height)
    if np.all(clear >= margin):  # every mark acceptable: V1 = 0 (the common case)
        return 0.0, np.zeros((len(clear), 2))
    psi, dpsi = barrier_profile(clear, margin)
    grad = np.stack([dpsi[:, 0] - dpsi[:, 1], dpsi[:, 2] - dpsi[:, 3]], axis=-1)
    return float(psi.sum()), grad


class OcclusionGeometry:
    """The polygons of a set of occlusion constraints, flattened once into edge arrays
    (``pt``, ``ea``, ``eb``: the constrained mark and the edge's two ends, per edge) for the
    compiled signed point-polygon distance (``scene-format.md``, :func:`nearest_edge`)."""

    def __init__(self, constraints: Sequence[OcclusionConstraint]) -> None:
        self.constraints = tuple(constraints)
        pt: list[int] = []
        ea: list[int] = []
        eb: list[int] = []
        owner: list[int] = []
        starts: list[int] = []
        for k, c in enumerate(self.constraints):
            poly = list(c.polygon)
            starts.append(len(ea))
            for i in range(len(poly)):
                pt.append(c.point)
                ea.append(poly[i])
                eb.append(poly[(i + 1) % len(poly)])
                owner.append(k)
        self.pt = np.array(pt, dtype=np.int64)
        self.ea = np.array(ea, dtype=np.int64)
        self.eb = np.array(eb, dtype=np.int64)
        self.starts = np.array(starts, dtype=np.int64)
        #: constraint k owns the edges ``bounds[k]:bounds[k + 1]``
        self.bounds = np.array([*starts, len(pt)], dtype=np.int64)
        self.zeta = np.array([c.min_distance for c in self.constraints], dtype=float)
        #: the largest mark index of any constraint (-1 without constraints)
        self.top_mark = int(max([*pt, *ea, *eb], default=-1))

    def __len__(self) -> int:
        return len(self.constraints)

    def distances(self, pixels: np.ndarray) -> np.ndarray:
        """Signed distance (pixels) of each constraint's mark to its polygon.

        pixels: (..., n, 2) -- one image or a batch.  Returns (..., K).
        """
        px = np.asarray(pixels, dtype=float)
        K = len(self.constraints)
        if not K:
            return np.zeros(px.shape[:-2] + (0,))
        self.check_marks(px)
        flat = np.ascontiguousarray(px.reshape((-1,) + px.shape[-2:]))
        out = np.empty((len(flat), K))
        _distances_into(flat, self.pt, self.ea, self.eb, self.bounds, out)
        return out.reshape(px.shape[:-2] + (K,))

    def check_marks(self, px: np.ndarray) -> None:
        """Every constraint's marks are among the (..., n, 2) pixels (the compiled distance
        does not check its indices)."""
        n = px.shape[-2] if px.ndim >= 2 else 0
        if px.ndim < 2 or px.shape[-1] != 2 or self.top_mark >= n:
            raise ValueError(
                f"pixels (..., n, 2) with n > {self.top_mark} expected (the constraints' "
                f"largest mark), got {px.shape}"
            )

    def _nearest_edges(self, px: np.ndarray) -> list[tuple[float, int, float, float, float]]:
        """Per constraint, in one image (n, 2): ``(signed distance, nearest edge, τ,
        offset x, offset y)`` (:func:`nearest_edge`)."""
        p = np.ascontiguousarray(px, dtype=float)
        self.check_marks(p)
        b = self.bounds
        return [
            nearest_edge(p, self.pt, self.ea, self.eb, b[k], b[k + 1])
            for k in range(len(self.constraints))
        ]

    def distance_gradients(self, pixels: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Signed distances (K,) and, per constraint, ``∂d_k/∂s`` as an (n, 2) array.

        pixels: (n, 2), one image.  The gradient is that of the nearest edge (exact wherever
        the nearest boundary point is unique; the distance to a convex polygon is C1
        outside it).
        """
        px = np.asarray(pixels, dtype=float)
        ds, grads = np.empty(len(self)), []
        for k, (d, e, tau, dx, dy) in enumerate(self._nearest_edges(px)):
            ds[k] = d
            g = np.zeros_like(px)
            if d != 0.0:
                nrm = np.array([dx, dy]) / d  # unit offset, times the sign of d
                g[self.pt[e]] += nrm
                g[self.ea[e]] -= (1.0 - tau) * nrm
                g[self.eb[e]] -= tau * nrm
            grads.append(g)
        return ds, grads

    def potential(
        self, pixels: np.ndarray, widths: Sequence[float], distances: np.ndarray | None = None
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """V2 = Σ_k χ_k ψ_{l_k}(d_k - ζ_k) and its gradient (§3.5.2, eq. 22 as its text says).

        pixels: (n, 2); widths: the influence ``l_k`` (pixels) of each constraint;
        distances: ``self.distances(pixels)`` if already known.
        Returns ``(V2 [pixels], dV2/ds (n, 2), d (K,) signed distances)``.
        """
        px = np.asarray(pixels, dtype=float)
        d = self.distances(px) if distances is None else distances
        grad = np.zeros_like(px)
        active = np.flatnonzero(d - self.zeta < np.asarray(widths, dtype=float))
        if not active.size:
            return 0.0, grad, d
        nearest = self._nearest_edges(px)
        total = 0.0
        for k in active:
            c = self.constraints[k]
            psi, dpsi = _profile(float(d[k]) - c.min_distance, float(widths[int(k)]))
            total += c.weight * psi
            dk, e, tau, dx, dy = nearest[k]
            if math.isfinite(dpsi) and dk != 0.0:  # at or past ζ: V2 = +inf, no gradient
                g = c.weight * dpsi / dk  # times the unit offset (sign of d included)
                gx, gy = g * dx, g * dy
                grad[self.pt[e]] += (gx, gy)
                grad[self.ea[e]] -= ((1.0 - tau) * gx, (1.0 - tau) * gy)
                grad[self.eb[e]] -= (tau * gx, tau * gy)
        return total, grad, d


@njit(cache=True)
def nearest_edge(
    px: np.ndarray, pt: np.ndarray, ea: np.ndarray, eb: np.ndarray, lo: int, hi: int
) -> tuple[float, int, float, float, float]:
    """The signed distance of a constraint whose polygon edges are ``lo:hi`` in the image
    ``px`` (n, 2), compiled: ``(signed distance, nearest edge, τ, offset x, offset y)``
    (pixels; the offset from the nearest boundary point to the mark), negative inside by the
    even-odd rule (``scene-format.md``)."""
    best, best_e, best_tau, bdx, bdy = np.inf, -1, 0.0, 0.0, 0.0
    inside = False
    for e in range(lo, hi):
        x, y = px[pt[e], 0], px[pt[e], 1]
        ax, ay = px[ea[e], 0], px[ea[e], 1]
        bx, by = px[eb[e], 0], px[eb[e], 1]
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        tau = ((x - ax) * ex + (y - ay) * ey) / ee if ee > 0.0 else 0.0
        tau = 0.0 if tau < 0.0 else (1.0 if tau > 1.0 else tau)
        dx, dy = x - ax - tau * ex, y - ay - tau * ey
        d2 = dx * dx + dy * dy
        if d2 < best:
            best, best_e, best_tau, bdx, bdy = d2, e, tau, dx, dy
        if (ay > y) != (by > y) and ax + (y - ay) * ex / ey > x:
            inside = not inside
    d = math.sqrt(best)
    return (-d if inside else d), best_e, best_tau, bdx, bdy


@njit(cache=True)
def occlusion_distances_into(
    px: np.ndarray,
    pt: np.ndarray,
    ea: np.ndarray,
    eb: np.ndarray,
    bounds: np.ndarray,
    out: np.ndarray,
) -> None:
    """Signed distances (K,) of every constraint in one image ``px`` (n, 2), into ``out``."""
    for k in range(len(bounds) - 1):
        out[k] = nearest_edge(px, pt, ea, eb, bounds[k], bounds[k + 1])[0]


@njit(cache=True)
def _distances_into(px, pt, ea, eb, bounds, out):
    """:func:`occlusion_distances_into` of M images px (M, n, 2) into out (M, K)."""
    for i in range(px.shape[0]):
        occlusion_distances_into(px[i], pt, ea, eb, bounds, out[i])


@njit(cache=True)
def profile_slope(delta: float, width: float) -> float:
    """``dψ_w/dδ`` of one clearance, compiled (:func:`barrier_profile`'s ``dpsi``): 0 beyond
    the zone, ``-inf`` at or past the limit."""
    c = min(delta, width)
    if c > 0.0:
        return 1.0 - (width / c) ** 2
    return -np.inf


def _profile(delta: float, width: float) -> tuple[float, float]:
    """``ψ_w(δ)`` and ``dψ/dδ`` for one clearance in plain floats: ``barrier_profile`` for the
    few active occlusion constraints of one image (numpy's overhead dominates there)."""
    if delta >= width:
        return 0.0, 0.0
    if delta <= 0.0:
        return math.inf, -math.inf
    r = width / delta
    return (width - delta) ** 2 / delta, 1.0 - r * r


def polygon_distance(
    point: np.ndarray, polygon: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Signed distance of a point to a polygon's boundary (``scene-format.md``; the
    ``||P_j - P_i||`` of eq. 21).

    point: (2,) pixels; polygon: (m, 2) vertices in order, pixels.
    Returns ``(d, dd/dpoint (2,), dd/dvertices (m, 2))``: ``d`` is the Euclidean distance to
    the boundary, negative inside.
    """
    poly = np.asarray(polygon, dtype=float)
    m = len(poly)
    geo = OcclusionGeometry([OcclusionConstraint(m, tuple(range(m)), 0.0)])
    px = np.vstack([poly, np.asarray(point, dtype=float)[None, :]])
    d, grads = geo.distance_gradients(px)
    return float(d[0]), grads[0][m], grads[0][:m]


def signed_area(polygon: np.ndarray) -> float:
    """Signed area (pixels^2) of an image polygon (m, 2) by the shoelace formula; its sign is
    the orientation of the vertex order (positive: counter-clockwise in (u, v) axes)."""
    p = np.asarray(polygon, dtype=float)
    u, v = p[:, 0], p[:, 1]
    nxt = np.concatenate([p[1:], p[:1]])  # each vertex's successor, cyclically
    return 0.5 * float(np.sum(u * nxt[:, 1] - nxt[:, 0] * v))


def occlusion_distances(
    pixels: np.ndarray, constraints: Sequence[OcclusionConstraint]
) -> np.ndarray:
    """Signed distance (pixels) of each constraint's mark to its polygon (eq. 21 with the
    distance of ``scene-format.md``).  pixels: (..., n, 2); returns (..., K)."""
    return OcclusionGeometry(constraints).distances(pixels)
