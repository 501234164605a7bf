"""The figures say what they show: every panel drawn (none left blank), every axis
labelled, the error panels' legends naming u, v and the marks, the occlusion constraints
drawn on the images, and every episode titled with its outcome, perturbation and seed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vsplan.control.experiments import figures
from vsplan.control.robot.robot import load_ur5
from vsplan.control.robot.servoing import Perturbation, simulate_scene
from vsplan.planner.camera import Camera

from conftest import load_scene


@pytest.fixture
def captured(monkeypatch):
    """The figures a function closes (kept to be inspected)."""
    import matplotlib.pyplot as plt

    close = plt.close
    kept: list = []
    monkeypatch.setattr(figures.plt, "close", kept.append)
    yield kept
    for fig in kept:
        close(fig)


def _episode(scene, controller, perturbation):
    return simulate_scene(scene, controller=controller, robot=load_ur5(), perturbation=perturbation)


@pytest.mark.parametrize("controller", ["planned", "classical"])
@pytest.mark.parametrize("occlusions", [True, False])
def test_episode_figures_have_no_blank_panel_and_say_what_happened(
    tmp_path, captured, controller, occlusions
):
    scene = json.loads(json.dumps(load_scene("mixed-1-004")))
    if not occlusions:
        scene["occlusions"] = []
    pert = Perturbation(noise_px=0.5, calibration_error=0.05, seed=7)
    run = _episode(scene, controller, pert)
    title = figures.episode_title("mixed-1-004", controller, run.episode, pert.describe())
    figures.episode_figure(
        tmp_path / "ep.png",
        Camera.from_dict(scene["camera"]),
        run.episode,
        None if run.plan is None else run.plan.features,
        [o["min_distance"] for o in scene["occlusions"]],
        title,
    )
    (fig,) = captured
    assert (tmp_path / "ep.png").stat().st_size > 20_000
    for ax in fig.axes:
        assert ax.axison and (ax.lines or ax.collections), ax.get_title()
        assert ax.get_xlabel() and ax.get_ylabel(), ax.get_title()
        assert ax.get_title()
    text = fig._suptitle.get_text()
    assert run.episode.metrics.outcome in text and "seed 7" in text
    assert "noise 0.5 px" in text and "calibration error 5 %" in text
    errors = fig.axes[3]  # image errors s - s_d
    labels = [t.get_text() for t in errors.get_legend().get_texts()]
    n = len(scene["initial"])
    assert labels[:2] == ["u", "v"] and labels[2:] == [f"mark {j}" for j in range(n)]
    if not occlusions:
        assert "border clearance" in fig.axes[2].get_title()


def test_the_images_show_the_occlusion_constraints(tmp_path, captured):
    scene = load_scene("paper-like")
    (c,) = scene["occlusions"]
    fig, ax = figures.plt.subplots()
    figures.plot_image(
        ax,
        Camera.from_dict(scene["camera"]),
        np.asarray(scene["initial"]),
        "initial",
        scene["faces"],
        occlusions=[(c["point"], c["polygon"])],
    )
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "occlusion polygon" in legend and "its mark" in legend
    (ring,) = [ln for ln in ax.lines if ln.get_label() == "occlusion polygon"]
    assert len(ring.get_xdata()) == len(c["polygon"]) + 1  # closed
    labels = [t for t in ax.texts]
    assert sorted(t.get_text() for t in labels) == sorted(str(j) for j in range(11))
