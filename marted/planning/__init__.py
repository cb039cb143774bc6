"""Path planning (thesis chapter 5): inflation, the heading-aware A*, tiers, smoothing, replanning.

Entry points: :class:`marted.planning.planner.Planner` (plan from scratch),
:class:`marted.planning.replan.Replanner` (a stream of sweeps), and
:func:`marted.planning.warm.warm_up` (compile the kernels before the daemon is READY).
"""
