"""The arm side: kinematics and limits (Pinocchio), smoothing (Ruckig), the PiPER driver and emulator.

Layering: nothing here imports torch, ``cueflow_rt.policy``, ``cueflow_rt.steer``,
``cueflow_rt.grounding`` or ``cueflow_rt.sim``.
"""
