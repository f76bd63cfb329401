"""``cueflow ground IMAGE "instruction"``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.grounding.cli import ground_main
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


@pytest.fixture(scope="module")
def scene_png(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    scene = build_scene(Setting.III, 7, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # The arm's waiting pose can hide a sticker (tests/test_grounding_offline.py covers that);
    # the CLI is tested on the bags alone.
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0), draw_arm=False
    )
    path = tmp_path_factory.mktemp("ground") / "scene.png"
    cv2.imwrite(str(path), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    tag = scene.target_bag.spec.tag_value
    assert tag is not None
    return path, tag


def test_grounds_and_writes_an_overlay(
    scene_png: tuple[Path, int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, tag = scene_png
    out = tmp_path / "overlay.png"
    assert ground_main([str(path), f"Give me the bag with order number {tag}", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"tag={tag}" in text and "setting III" in text
    assert f"pick up the bag with order number {tag} and put it into the box" in text
    assert "grounded:" in text and "patch (row" in text
    overlay, original = cv2.imread(str(out)), cv2.imread(str(path))
    assert overlay is not None and original is not None
    assert overlay.shape == (720, 1280, 3)
    assert not np.array_equal(overlay, original)


def test_not_found_and_unparsable(
    scene_png: tuple[Path, int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = scene_png
    assert ground_main([str(path), "the order number 9 bag", "-o", str(tmp_path / "a.png")]) == 2
    assert "not found" in capsys.readouterr().out
    assert ground_main([str(path), "put it in the box", "-o", str(tmp_path / "b.png")]) == 2
    assert "parse: failed (no_target)" in capsys.readouterr().out
    assert ground_main([str(tmp_path / "missing.png"), "the red bag"]) == 1


def test_vlm_backend_needs_local_weights(scene_png: tuple[Path, int], tmp_path: Path) -> None:
    path, _ = scene_png
    assert ground_main([str(path), "the red bag", "--backend", "vlm"]) == 1
    missing = str(tmp_path / "nothing-here")
    assert ground_main([str(path), "the red bag", "--backend", "vlm", "--vlm", missing]) == 1


def test_a_workspace_crop_grounds_on_its_own_grid(
    scene_png: tuple[Path, int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt.grounding.transform import PolicyImageTransform

    path, tag = scene_png
    instruction = f"Give me the bag with order number {tag}"
    crop = ["--policy-size", "64x64", "--patch", "2", "-o", str(tmp_path / "c.png")]
    roi = (242, 48, 672, 672)
    for box in (None, roi):
        extra = [] if box is None else ["--roi", ",".join(map(str, box))]
        assert ground_main([str(path), instruction, *crop, *extra]) == 0
        line = next(x for x in capsys.readouterr().out.splitlines() if "patch (row" in x)
        centroid = line.split("(")[1].split(")")[0]
        x, y = (float(v) for v in centroid.split(","))
        row, col = PolicyImageTransform(1280, 720, 64, 64, 2, roi=box).patch_index((x, y))
        assert f"patch (row {row}, col {col}) of 32x32" in line, box
        if box is None:
            letterboxed = (row, col)
    assert (row, col) != letterboxed  # the cut moved the bag to another patch
    # A box that leaves the frame is refused with the transform's own message.
    assert ground_main([str(path), instruction, *crop, "--roi", "900,48,672,672"]) == 1
    assert "outside the 1280x720 frame" in capsys.readouterr().out
