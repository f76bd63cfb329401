"""The simulated delivery world: objects and their state (``objects``), seeded scenes for the
paper's settings and viewpoints (``scene``, ``setup``), and cameras rendered from the world and the
arm's kinematics (``camera``, ``render``).

Layering: imports ``cueflow_rt.arm`` and ``cueflow_rt.config`` only; nothing here imports torch
or ``cueflow_rt.grounding``.
"""

from cueflow_rt.sim.camera import Camera, Intrinsics
from cueflow_rt.sim.objects import Bag, BagSpec, Descriptor, DropBox, WorldState
from cueflow_rt.sim.render import ARM_ID, CRATE_ID, Frame, Renderer, RenderOptions
from cueflow_rt.sim.scene import Scene, SceneConfig, Setting, Viewpoint, make_scene, wrist_camera

__all__ = [
    "ARM_ID",
    "CRATE_ID",
    "Bag",
    "BagSpec",
    "Camera",
    "Descriptor",
    "DropBox",
    "Frame",
    "Intrinsics",
    "RenderOptions",
    "Renderer",
    "Scene",
    "SceneConfig",
    "Setting",
    "Viewpoint",
    "WorldState",
    "make_scene",
    "wrist_camera",
]
