"""The simulated delivery world: objects and their state (``objects``), seeded scenes for the
paper's settings and viewpoints (``scene``, ``setup``), and cameras rendered from the world and the
arm's kinematics (``camera``, ``render``).

Layering: builds on ``cueflow_rt.arm``, ``cueflow_rt.config``, the task vocabulary in
``cueflow_rt.domain`` and System 2's cue and backend types (``oracle`` is a grounding backend that
reads the world); System 2 never imports the simulator. Only ``dataset`` (the training-set
reader) imports torch.
"""

from cueflow_rt.domain import Descriptor, Setting
from cueflow_rt.sim.camera import Camera, Intrinsics
from cueflow_rt.sim.objects import Bag, BagSpec, DropBox, WorldState
from cueflow_rt.sim.render import ARM_ID, CRATE_ID, Frame, Renderer, RenderOptions
from cueflow_rt.sim.scene import Scene, SceneConfig, Viewpoint, make_scene, wrist_camera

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
