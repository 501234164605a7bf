"""vsplan.control.experiments -- experiments on the simulated robot.

``evaluation``             ``vsplan evaluate``: every scene x every method, success rates
                           (``EvaluationRow``, the summary, the Markdown report)
``demo``                   ``vsplan demo``: the paper's experiment (§6, Figs. 5-7)
``figures``                matplotlib figures of plans and episodes (Agg backend)
``reference_consistency``  how far a planned image trajectory is from every image of the
                           true target: the lower bound of the tracking error

Imports: the simulated robot (``vsplan.control.robot``), the laws, the planner, the
shipped scenes (``vsplan.scenes``) and the SDK (``vsplan.client``: its errors); never the
server.
"""
