"""Figures of plans and episodes, like the paper's Figs. 5-7 (matplotlib, Agg backend).

Every function draws into a given ``Axes``; :func:`episode_figure` composes a whole episode
(``vsplan simulate --plot``) and ``demo.py`` the paper's figures.  Image axes are in pixels
with ``v`` pointing down, as the camera sees it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vsplan.control.robot.simulation import Episode  # noqa: E402
from vsplan.planner.camera import Camera  # noqa: E402

_COLORS = plt.get_cmap("tab20")


def _image_axes(ax, camera: Camera, title: str) -> None:
    W, H = camera.width, camera.height
    ax.add_patch(plt.Rectangle((0, 0), W, H, fill=False, lw=1.5, color="k"))
    ax.set_xlim(-0.35 * W, 1.35 * W)
    ax.set_ylim(1.35 * H, -0.35 * H)
    ax.set_aspect("equal")
    ax.set_xlabel("u (pixels)")
    ax.set_ylabel("v (pixels)")
    ax.set_title(title, fontsize=10)


def _label_marks(ax, marks: np.ndarray, min_gap_px: float = 14.0) -> None:
    """Number the marks, each label moved to the first of eight offsets where it keeps
    ``min_gap_px`` (in the image) from the labels already placed (a dense cluster of
    marks keeps its labels legible)."""
    offsets = [(4, 4), (-12, 4), (4, -12), (-12, -12), (10, 0), (-16, 0), (0, 10), (0, -16)]
    placed: list[np.ndarray] = []
    scale = max(1.0, float(np.ptp(ax.get_xlim())) / 600.0)  # offsets in points ~ pixels
    for j, (u, v) in enumerate(marks):
        for du, dv in offsets:
            at = np.array([u + scale * du, v - scale * dv])
            if all(np.hypot(*(at - p)) >= min_gap_px * scale for p in placed):
                break
        placed.append(at)
        ax.annotate(
            str(j),
            (u, v),
            textcoords="offset points",
            xytext=(du, dv),
            fontsize=7,
            bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7},
        )


def plot_image(
    ax,
    camera: Camera,
    marks: np.ndarray,
    title: str,
    faces: dict[str, Sequence[int]] | None = None,
    highlight: Sequence[int] = (),
    occlusions: Sequence[tuple[int, Sequence[int]]] = (),
) -> None:
    """The marks of one image (n, 2) pixels, numbered, faces filled, each occlusion
    constraint ``(point, polygon)`` drawn (its polygon's outline in red, its mark ringed);
    the ``highlight`` marks ringed in red."""
    _image_axes(ax, camera, title)
    for k, (name, idx) in enumerate((faces or {}).items()):
        pts = marks[list(idx)]
        if len(pts) >= 3:
            ax.fill(pts[:, 0], pts[:, 1], alpha=0.15, color=_COLORS(2 * k), label=f"face {name}")
    for q, (point, polygon) in enumerate(occlusions):
        ring = marks[list(polygon) + [polygon[0]]]
        ax.plot(
            ring[:, 0],
            ring[:, 1],
            color="r",
            lw=1.4,
            ls="--",
            label="occlusion polygon" if q == 0 else None,
        )
        ax.scatter(
            *marks[point],
            s=90,
            facecolors="none",
            edgecolors="r",
            lw=1.2,
            zorder=4,
            label="its mark" if q == 0 else None,
        )
    ax.scatter(marks[:, 0], marks[:, 1], s=14, c="k", zorder=3)
    if len(highlight):
        hl = marks[list(highlight)]
        ax.scatter(hl[:, 0], hl[:, 1], s=60, facecolors="none", edgecolors="r", lw=1.5, zorder=4)
    ax.set_xlim(0, camera.width)
    ax.set_ylim(camera.height, 0)
    _label_marks(ax, marks)
    if faces or occlusions:
        ax.legend(fontsize=7, loc="lower right")


def plot_trajectories(
    ax,
    camera: Camera,
    features: np.ndarray,
    title: str,
    initial: np.ndarray | None = None,
    desired: np.ndarray | None = None,
) -> None:
    """Image trajectories (N, n, 2) pixels on the image rectangle, one color per mark
    (numbered at its start); initial marks as circles, desired ones as crosses."""
    _image_axes(ax, camera, title)
    for j in range(features.shape[1]):
        ax.plot(features[:, j, 0], features[:, j, 1], lw=1.0, color=_COLORS(j % 20))
    first = features[0] if initial is None else initial
    last = features[-1] if desired is None else desired
    ax.scatter(
        first[:, 0], first[:, 1], s=18, facecolors="none", edgecolors="k", label="initial", zorder=3
    )
    ax.scatter(last[:, 0], last[:, 1], s=22, marker="x", c="r", label="desired", zorder=3)
    lo = np.minimum(features.reshape(-1, 2).min(axis=0), 0)
    hi = np.maximum(features.reshape(-1, 2).max(axis=0), [camera.width, camera.height])
    pad = 0.05 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(hi[1] + pad[1], lo[1] - pad[1])
    _label_marks(ax, first)
    ax.legend(fontsize=7, loc="lower right")


def plot_occlusion_distance(
    ax,
    times: np.ndarray,
    distance: np.ndarray,
    zeta: float,
    title: str,
    label: str = "d",
    style: dict | None = None,
) -> None:
    """The mark-to-polygon distance (pixels) over time (s), with the ζ line; ``style``:
    matplotlib line keywords (a planned curve under an executed one: wide and light)."""
    ax.plot(times, distance, **({"lw": 1.2} | (style or {})), label=label)
    ax.axhline(zeta, color="r", ls="--", lw=1.0, label=f"ζ = {zeta:g} px")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (pixels)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)


def plot_border_clearance(
    ax, times: np.ndarray, features: np.ndarray, camera: Camera, title: str
) -> None:
    """The smallest distance of any mark to an image limit (pixels) over time (s): where
    a scene has no occlusion constraint, the constraint that remains."""
    from vsplan.planner.barriers import border_clearances

    clear = border_clearances(features, camera.width, camera.height).min(axis=(1, 2))
    ax.plot(times, clear, lw=1.2, label="smallest clearance")
    ax.axhline(0.0, color="r", ls="--", lw=1.0, label="image limit")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance to the image limits (pixels)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)


def plot_errors(ax, times: np.ndarray, errors: np.ndarray, title: str) -> None:
    """Per-coordinate errors (F, n, 2) pixels over time: one color per mark, u solid, v
    dashed (both said in the legend, with the marks' colors)."""
    from matplotlib.lines import Line2D

    n = errors.shape[1]
    for j in range(n):
        c = _COLORS(j % 20)
        ax.plot(times, errors[:, j, 0], lw=0.8, color=c)
        ax.plot(times, errors[:, j, 1], lw=0.8, color=c, ls="--")
    handles = [
        Line2D([], [], color="k", lw=0.8, label="u"),
        Line2D([], [], color="k", lw=0.8, ls="--", label="v"),
    ] + [Line2D([], [], color=_COLORS(j % 20), lw=2, label=f"mark {j}") for j in range(n)]
    ax.legend(handles=handles, fontsize=6, ncol=2 + n // 8, loc="upper right")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error (pixels)")
    ax.set_title(title, fontsize=10)


def plot_velocities(ax, times: np.ndarray, twists: np.ndarray, title: str) -> None:
    """The camera twist (F, 6): v in cm/s (solid), ω in deg/s (dashed)."""
    names = ("vx", "vy", "vz")
    for k in range(3):
        ax.plot(times, 100.0 * twists[:, k], lw=1.0, label=f"{names[k]} (cm/s)")
    for k in range(3):
        ax.plot(times, np.degrees(twists[:, 3 + k]), lw=1.0, ls="--", label=f"ω{'xyz'[k]} (deg/s)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("v (cm/s), ω (deg/s)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6, ncol=2)


def episode_title(name: str, controller: str, episode: Episode, perturbation: str) -> str:
    """An episode figure's title: the scene, the controller, the outcome (with the final
    error) and the perturbation with its seed."""
    m = episode.metrics
    return (
        f"{name}: {controller} -- {m.outcome}, final error {m.final_error_px:.2f} px -- "
        f"{perturbation}"
    )


def episode_figure(
    path: str | Path,
    camera: Camera,
    episode: Episode,
    planned: np.ndarray | None,
    zetas: Sequence[float],
    title: str,
) -> Path:
    """A 2x3 figure of an episode (planned and followed trajectories -- the initial and
    desired images without a plan --, occlusion distance -- the border clearance without
    an occlusion constraint --, image errors, tracking errors, velocities), written to
    ``path`` (PNG); no panel is left blank.  ``title``: see :func:`episode_title`."""
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    if planned is not None:
        plot_trajectories(axes[0, 0], camera, planned, "planned trajectories")
    else:
        plot_trajectories(
            axes[0, 0],
            camera,
            np.stack([episode.features[0], episode.desired]),
            "no plan: initial and desired images (straight segments)",
            desired=episode.desired,
        )
    plot_trajectories(
        axes[0, 1], camera, episode.features, "followed trajectories", desired=episode.desired
    )
    if episode.occlusion_px.shape[1]:
        for k, zeta in enumerate(zetas):
            plot_occlusion_distance(
                axes[0, 2],
                episode.times,
                episode.occlusion_px[:, k],
                zeta,
                "occlusion distance (executed)",
                label=f"constraint {k}",
            )
    else:
        plot_border_clearance(
            axes[0, 2],
            episode.times,
            episode.features,
            camera,
            "no occlusion constraint: border clearance (executed)",
        )
    plot_errors(
        axes[1, 0], episode.times, episode.features - episode.desired, "image errors s - s_d"
    )
    if planned is not None:
        plot_errors(
            axes[1, 1],
            episode.times,
            episode.features - episode.reference,
            "tracking errors s - s*(t)",
        )
    else:
        err = np.linalg.norm(episode.features - episode.desired, axis=2).max(axis=1)
        axes[1, 1].plot(episode.times, err, lw=1.2, label="largest |s - s_d|")
        axes[1, 1].set_yscale("log")
        axes[1, 1].set_xlabel("t (s)")
        axes[1, 1].set_ylabel("error (pixels, log)")
        axes[1, 1].set_title("no reference to track: the largest image error", fontsize=10)
        axes[1, 1].legend(fontsize=7)
    plot_velocities(axes[1, 2], episode.times, episode.twists, "camera velocity")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
