"""The refinement NLP written out knot by knot as one CasADi expression: the slow reference
of ``vsplan.planner.path_refinement._Solver``.

The planner's solver assembles its derivatives from those of one knot (mapped over the
knots, placed block-diagonally) and hands them to IPOPT.  This module states the same
problem the plain way -- every row of every knot in one SX expression, the projection with
its division by Z, Rodrigues' formula with the cosine -- and lets CasADi differentiate the
whole of it, as the planner did before; ``tests/test_path_refinement.py`` requires the two
to agree on every value, Jacobian and Hessian entry, and on IPOPT's solutions.

The parameter vector has the planner's layout (``_Solver.pack``): the column-major ``vec``
of P (n, 3), cam (7,) = fx, fy, cx, cy, skew, W, H, margins (n, 4), ends (6, 2),
zeta (K,), orient (K, M), weights (2,) = (length weight, h_max).
"""

from __future__ import annotations

from typing import Any

import casadi as ca


def written_out(n: int, M: int, structure: tuple[tuple[int, ...], ...]) -> dict[str, Any]:
    """The symbols ``x`` (6 M,), ``p``, the cost ``f`` and the rows ``g`` (``5n+K`` per knot,
    knot by knot, then the ``M + 1`` steps) of the NLP of this shape, as SX expressions."""
    K = len(structure)
    x = ca.SX.sym("x", 6 * M)
    P, cam, margins = ca.SX.sym("P", n, 3), ca.SX.sym("cam", 7), ca.SX.sym("margins", n, 4)
    ends, zeta = ca.SX.sym("ends", 6, 2), ca.SX.sym("zeta", K)
    orient, weights = ca.SX.sym("orient", K, M), ca.SX.sym("w", 2)
    p = ca.vertcat(*[ca.vec(a) for a in (P, cam, margins, ends, zeta, orient, weights)])
    fx, fy, cx, cy, sk, W, H = (cam[i] for i in range(7))
    knots = [ends[:, 0]] + [x[6 * k : 6 * k + 6] for k in range(M)] + [ends[:, 1]]
    rows = []
    for k in range(1, M + 1):
        t, w = knots[k][:3], knots[k][3:]
        th = ca.norm_2(w)
        Wx = ca.skew(w)
        R = ca.SX.eye(3) + ca.sin(th) / th * Wx + (1 - ca.cos(th)) / th**2 * (Wx @ Wx)
        us, vs, zs = [], [], []
        for j in range(n):
            Xc = R.T @ (P[j, :].T - t)
            u = fx * Xc[0] / Xc[2] + sk * Xc[1] / Xc[2] + cx
            v = fy * Xc[1] / Xc[2] + cy
            us.append(u)
            vs.append(v)
            zs.append(Xc[2])
        for limit in range(4):
            for j in range(n):
                clearance = (us[j], W - us[j], vs[j], H - vs[j])[limit]
                rows.append((clearance - margins[j, limit]) * zs[j])
        rows += [zs[j] - 0.05 for j in range(n)]
        for q, (j, *poly) in enumerate(structure):
            s_e = []
            for e in range(len(poly)):
                a, b = poly[e], poly[(e + 1) % len(poly)]
                ex, ey = us[b] - us[a], vs[b] - vs[a]
                cross = ex * (vs[j] - vs[a]) - ey * (us[j] - us[a])
                s_e.append(orient[q, k - 1] * cross / ca.sqrt(ex**2 + ey**2 + 1e-12))
            soft = ca.logsumexp(ca.vertcat(*s_e)) - ca.log(len(poly))  # β = 1 / px
            rows.append(soft - zeta[q])
    steps = [ca.sumsqr(knots[k + 1] - knots[k]) - weights[1] ** 2 for k in range(M + 1)]
    acc = sum(ca.sumsqr(knots[k + 1] - 2 * knots[k] + knots[k - 1]) for k in range(1, M + 1))
    energy = sum(ca.sumsqr(knots[k + 1] - knots[k]) for k in range(M + 1))
    f = acc * (M + 1) ** 2 + weights[0] * energy * (M + 1)
    return {"x": x, "p": p, "f": f, "g": ca.vertcat(*rows, *steps)}


def derivatives(problem: dict[str, Any]) -> ca.Function:
    """(x, p, lam_f, lam_g) -> (f, g, grad f, jac g, the upper triangle of the Hessian of
    ``lam_f f + lam_gᵀ g``): CasADi's differentiation of the whole written-out problem."""
    x, p, f, g = problem["x"], problem["p"], problem["f"], problem["g"]
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
    hess = ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0]
    return ca.Function(
        "reference",
        [x, p, lam_f, lam_g],
        [f, g, ca.gradient(f, x), ca.jacobian(g, x), ca.triu(hess)],
    )


def reference_solver(problem: dict[str, Any], options: dict[str, Any]) -> ca.Function:
    """IPOPT on the written-out problem, CasADi generating every derivative itself."""
    keys = ("x", "p", "f", "g")
    return ca.nlpsol("reference", "ipopt", {k: problem[k] for k in keys}, options)
