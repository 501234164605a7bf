"""vsplan.control.experiments -- experiments on the simulated robot.

``evaluation``             ``vsplan evaluate``: every scene x every method, success rates
                           (``EvaluationRow``, the summary, the Markdown report)
``demo``                   ``vsplan demo``: the paper's experiment (§6, Figs. 5-7)
``figures``                matplotlib figures of plans and episodes (Agg backend)
``reference_consistency``  how far a planned image trajectory is from every image of the
                           true target: the lower bound of the tracking error

Imports: the simulated robot (``vsplan.control.robot``), the laws, the planner and the
shipped scenes (``vsplan.scenes``); the SDK (``vsplan.client``) is allowed too (none needs it:
a refused plan is the robot's ``PlanRefused``); never the server
(``tests/test_reference_protocol.py`` checks these imports).
"""
