"""vsplan.control.laws -- the control laws: what turns a measured image into a camera twist.

``tracking_law``    the tracking law of §5 (``PlannedTracker``, with optional integral
                    action), classical IBVS (``ClassicalIBVS``), the gains, and the protocols
                    ``ReferenceTrajectory`` (what a law asks of a plan) and ``Controller``
``safety_filter``   ``SafetyFilter``: the quadratic program that keeps the measured image's
                    clearances (image borders, occlusion distances) in the closed loop

Imports: the planner (``vsplan.planner``: the camera, ``L``, the barriers) and numpy,
scipy, quadprog; never the SDK (``vsplan.client``), the simulator (``vsplan.control.robot``,
Pinocchio) or the experiments -- a law takes any ``ReferenceTrajectory``, which the
planner's ``Plan`` and the SDK's ``Plan`` both satisfy (``tests/test_reference_protocol.py``
checks both, and these imports).
"""
