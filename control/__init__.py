"""vsplan.control -- the robot side: control laws, the simulated robot, experiments.

=================  ===========================================================================
``laws``           the control laws (§5 and beyond): the tracker, classical IBVS, the filter
``robot``          the simulated eye-in-hand UR5 and a scene's episode on it
``experiments``    the evaluation, the paper's demo and its figures, the reference bounds
``cli``            the commands ``vsplan simulate``, ``vsplan demo``, ``vsplan evaluate``
=================  ===========================================================================

The sub-packages import one way: ``experiments`` -> ``robot`` -> ``laws``, each also the
planner (``cli`` may import all three); the laws import neither the SDK nor the simulator.
"""
