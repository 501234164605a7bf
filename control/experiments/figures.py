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


def plot_image(
    ax,
    camera: Camera,
    marks: np.ndarray,
    title: str,
    faces: dict[str, Sequence[int]] | None = None,
    highlight: Sequence[int] = (),
) -> None:
    """The marks of one image (n, 2) pixels, numbered, faces outlined; the ``highlight``
    marks in red."""
    _image_axes(ax, camera, title)
    for k, (name, idx) in enumerate((faces or {}).items()):
        pts = marks[list(idx)]
        if len(pts) >= 3:
            ax.fill(pts[:, 0], pts[:, 1], alpha=0.15, color=_COLORS(2 * k), label=name)
    ax.scatter(marks[:, 0], marks[:, 1], s=14, c="k", zorder=3)
    if len(highlight):
        hl = marks[list(highlight)]
        ax.scatter(hl[:, 0], hl[:, 1], s=60, facecolors="none", edgecolors="r", lw=1.5, zorder=4)
    for j, (u, v) in enumerate(marks):
        ax.annotate(str(j), (u, v), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax.set_xlim(0, camera.width)
    ax.set_ylim(camera.height, 0)


def plot_trajectories(
    ax,
    camera: Camera,
    features: np.ndarray,
    title: str,
    initial: np.ndarray | None = None,
    desired: np.ndarray | None = None,
) -> None:
    """Image trajectories (N, n, 2) pixels on the image rectangle; initial marks as circles,
    desired ones as crosses."""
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
    ax.legend(fontsize=7, loc="lower right")


def plot_occlusion_distance(
    ax, times: np.ndarray, distance: np.ndarray, zeta: float, title: str, label: str = "d"
) -> None:
    """The mark-to-polygon distance (pixels) over time (s), with the ζ line."""
    ax.plot(times, distance, lw=1.2, label=label)
    ax.axhline(zeta, color="r", ls="--", lw=1.0, label=f"ζ = {zeta:g} px")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (pixels)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)


def plot_errors(ax, times: np.ndarray, errors: np.ndarray, title: str) -> None:
    """Per-coordinate errors (F, n, 2) pixels over time: u solid, v dashed."""
    for j in range(errors.shape[1]):
        c = _COLORS(j % 20)
        ax.plot(times, errors[:, j, 0], lw=0.8, color=c)
        ax.plot(times, errors[:, j, 1], lw=0.8, color=c, ls="--")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("pixels")
    ax.set_title(title, fontsize=10)


def plot_velocities(ax, times: np.ndarray, twists: np.ndarray, title: str) -> None:
    """The camera twist (F, 6): v in cm/s, ω in deg/s."""
    names = ("vx", "vy", "vz")
    for k in range(3):
        ax.plot(times, 100.0 * twists[:, k], lw=1.0, label=f"{names[k]} (cm/s)")
    for k in range(3):
        ax.plot(times, np.degrees(twists[:, 3 + k]), lw=1.0, ls="--", label=f"ω{'xyz'[k]} (deg/s)")
    ax.set_xlabel("t (s)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6, ncol=2)


def episode_figure(
    path: str | Path,
    camera: Camera,
    episode: Episode,
    planned: np.ndarray | None,
    zetas: Sequence[float],
    title: str,
) -> Path:
    """A 2x3 figure of an episode (planned and followed trajectories, occlusion distance,
    image errors, tracking errors, velocities), written to ``path`` (PNG)."""
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    if planned is not None:
        plot_trajectories(axes[0, 0], camera, planned, "planned trajectories")
    else:
        axes[0, 0].set_axis_off()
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
        axes[0, 2].set_axis_off()
    plot_errors(
        axes[1, 0], episode.times, episode.features - episode.desired, "image errors s - s_d"
    )
    plot_errors(
        axes[1, 1], episode.times, episode.features - episode.reference, "tracking errors s - s*(t)"
    )
    plot_velocities(axes[1, 2], episode.times, episode.twists, "camera velocity")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
