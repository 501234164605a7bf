"""vsplan.control.robot -- the simulated eye-in-hand UR5 and the episodes it runs.

``robot``            the UR5 of ``example-robot-data`` with a camera (Pinocchio), IK;
                     ``ur5()`` (exported here): the default UR5, built once per process
``scene_placement``  where a scene's target goes in the robot's workspace (``oMstar``)
``simulation``       one episode at 1 kHz (``run_episode``), its ``Episode`` and
                     ``EpisodeMetrics``
``servoing``         a scene end to end (``simulate_scene``): what the camera sees, the
                     plan (in-process from the planner, or from a service through the SDK),
                     the placement, the law and the episode -- the engine of
                     ``vsplan simulate``

Imports: the laws (``vsplan.control.laws``), the planner, Pinocchio, and -- ``servoing``
only, for plans from a service -- the SDK (``vsplan.client``); never the experiments, the
scenes package or the server.
"""

from .robot import ur5

__all__ = ["ur5"]
