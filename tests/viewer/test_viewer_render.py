"""``moirs render``: PNG pictures of a sequence with no display and no GPU."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from common.model.sequence import parse_sequence
from moirs.cli import main
from viewer.raster import encode_png
from viewer.render import ViewerError, render_sequence


def _casing_orange(image: np.ndarray) -> np.ndarray:
    """Pixels of the casings' orange (0.93, 0.55, 0.14) under any of the renderer's shades."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 80) & (r > 1.3 * g) & (g > 1.8 * b)


def test_render_command_writes_a_png_of_the_requested_size(tmp_path: Path) -> None:
    out = tmp_path / "arm.png"
    assert main(["render", "H1-H4-L4", "-o", str(out), "--width", "320", "--height", "200"]) == 0
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n")
    image = Image.open(io.BytesIO(data))
    assert image.size == (320, 200)
    pixels = np.asarray(image.convert("RGB"))
    assert pixels.std() > 20, "the picture is (nearly) one flat colour"
    # The arm is there, and shaded: its orange takes several brightness levels.
    orange = _casing_orange(pixels)
    assert orange.sum() > 200
    assert len(np.unique(pixels[orange].sum(axis=1) // 20)) >= 3


def test_joint_angles_move_the_arm_in_the_picture() -> None:
    sequence = parse_sequence("H1-H4-L4")
    straight = render_sequence(sequence, [0.0, 0.0, 0.0], width=160, height=120)
    bent = render_sequence(sequence, [0.0, 1.5, 0.0], width=160, height=120)
    assert straight.shape == bent.shape == (120, 160, 3)
    changed = np.abs(straight.astype(int) - bent.astype(int)).sum(axis=2) > 30
    assert changed.mean() > 0.02


def test_png_encoder_round_trips() -> None:
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, size=(17, 23, 3), dtype=np.uint8)
    decoded = np.asarray(Image.open(io.BytesIO(encode_png(image))).convert("RGB"))
    assert np.array_equal(decoded, image)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--q", "0.1"], "expected 2 joint angles"),
        (["--width", "3"], "image width must be an integer in 16..4096 px, got 3"),
    ],
)
def test_bad_render_requests_exit_2_naming_the_value(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    out = tmp_path / "x.png"
    assert main(["render", "H1-L1", "-o", str(out), *argv]) == 2
    assert expected in capsys.readouterr().err
    assert not out.exists()


def test_render_rejects_non_finite_angles() -> None:
    with pytest.raises(ViewerError, match="finite"):
        render_sequence(parse_sequence("H1-L1"), [0.0, float("nan")], width=32, height=32)


def _count(image: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 40) -> int:
    return int((np.abs(image.astype(int) - np.array(rgb)).max(axis=2) < tolerance).sum())


def test_render_draws_the_mount_and_the_axis_triad() -> None:
    # H3-L4 stands at z = 0: a mounting plate, no pedestal; the farm arm reaches below its
    # base at q = 0: a pedestal down to the lowered floor, so more mount grey.
    flat = render_sequence(parse_sequence("H3-L4"), width=480, height=360)
    low = render_sequence(parse_sequence("H1-L3(pivot=90,port=45)-L1"), width=480, height=360)
    r, g, b = (flat[..., i].astype(int) for i in range(3))
    assert ((r > 150) & (g < 90) & (b < 90)).sum() > 40, "no red x axis"
    assert ((g > 110) & (r < 90) & (b < 100)).sum() > 40, "no green y axis"
    assert ((b > 150) & (r < 90) & (g < 120)).sum() > 40, "no blue z axis"

    def mount_grey(image: np.ndarray) -> int:
        c = image.astype(int)
        spread = c.max(axis=2) - c.min(axis=2)
        return int(((spread < 14) & (c.max(axis=2) < 110) & (c.min(axis=2) > 40)).sum())

    assert mount_grey(flat) > 300
    assert mount_grey(low) > mount_grey(flat) * 1.5


def test_design_picture_labels_every_target_and_says_which_pose_reaches_it() -> None:
    from common.model.scene import farm_cell_scene, scene_targets
    from design.picture import render_design
    from viewer.annotate import rgb255

    scene = farm_cell_scene()
    targets = {name: p.tolist() for name, p in scene_targets(scene).items()}
    names = list(targets)
    seq = parse_sequence("H2-L2(pivot=75)-L4(pivot=-45)")
    poses = [[0.0, 0.0, 0.0], [0.6, 0.2, -0.3]]
    plain = render_design(seq, scene, poses, targets)
    labelled = render_design(seq, scene, poses, targets, pose_targets=names[:2])
    assert labelled.shape == (640, 960, 3)
    # The legend box (top right, white) names the poses: its white area is there.
    legend = labelled[10:110, 620:955]
    assert (legend.min(axis=2) > 245).mean() > 0.5
    # Pose 2's tint marks its target and legend line; targets no pose reaches keep the green.
    pose2 = rgb255((0.20, 0.45, 0.85))
    assert _count(labelled, pose2, 30) > _count(plain, pose2, 30) + 30
    green = rgb255((0.15, 0.65, 0.30))
    assert _count(plain, green, 30) > 4 * 30  # four labelled markers
