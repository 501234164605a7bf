"""The closed loop on the simulated UR5: the safety filter keeps the occlusion constraints
that the open-loop law breaks under perception error -- judged by brute-force distances of
the true marks -- with the same placement, and without changing noise-free runs."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.control.experiments.evaluation import scene_seed
from vsplan.control.robot import ur5
from vsplan.control.robot.servoing import Perturbation, simulate_scene
from vsplan.control.robot.simulation import SimulationSettings
from vsplan.scenes.generator import generate

from conftest import boundary_distance_brute

#: Generated scenes (seed 1201, kind "occlusion") on which the open-loop law breaks ζ at
#: 1 px noise and 10 % calibration error (evaluation seed 0).
BROKEN_OPEN_LOOP = (5, 48)


def _true_clearance(run, scene) -> float:
    """The smallest brute-force distance minus ζ of the true marks, over every frame."""
    worst = np.inf
    for o in scene["occlusions"]:
        for px in run.episode.features:
            d = boundary_distance_brute(px[o["point"]], px[o["polygon"]], samples=400)
            worst = min(worst, d - o["min_distance"])
    return float(worst)


@pytest.fixture(scope="module")
def scenes():
    return generate(max(BROKEN_OPEN_LOOP) + 1, 1201, "occlusion")


@pytest.mark.parametrize("index", BROKEN_OPEN_LOOP)
def test_the_closed_loop_keeps_the_occlusion_the_open_loop_breaks(scenes, index):
    scene = scenes[index]
    pert = Perturbation(noise_px=1.0, calibration_error=0.1, seed=scene_seed(0, scene["name"]))
    settings = SimulationSettings(converge_px=2.5)
    runs = {
        cl: simulate_scene(scene, robot=ur5(), perturbation=pert, settings=settings, closed_loop=cl)
        for cl in (False, True)
    }
    # the brute-force distance is unsigned: it is the clearance while the mark is outside
    # its polygon, which the 'converged' outcomes guarantee (the simulator stops a hidden
    # mark as 'occluded')
    assert runs[False].episode.outcome == "converged"
    assert _true_clearance(runs[False], scene) < 0.0
    assert _true_clearance(runs[True], scene) >= 0.0
    assert runs[True].episode.metrics.filter_active_frames > 0
    assert runs[True].episode.outcome == "converged"
    for key in ("oMstar", "q_initial"):  # the same robot set-up for both
        a, b = getattr(runs[False].placement, key), getattr(runs[True].placement, key)
        np.testing.assert_array_equal(
            a.homogeneous if hasattr(a, "homogeneous") else a,
            b.homogeneous if hasattr(b, "homogeneous") else b,
        )
