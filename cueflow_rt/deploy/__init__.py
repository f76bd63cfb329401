"""Deployment: the robot bridge process (``cueflow bridge``) and the one-command embedded
demo (``cueflow demo``).

Robot side (``check``, ``cameras``, ``loop``, ``motion``, ``runner``, ``bridge``): no torch, no
policy, steering or simulator at import time; the simulated cameras (``simcams``) and the demo
(``demo``) are the workstation's and import the simulator.
"""
