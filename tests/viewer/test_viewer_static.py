"""``moirs view --sequence``'s viewer in-process: sliders move the arm, frames can be shown."""

from __future__ import annotations

import numpy as np

from common.model.sequence import parse_sequence
from tests.conftest import wait_for
from viewer.model import joint_frames, tool_trace
from viewer.scene import start_server
from viewer.static import StaticView


def test_sliders_move_the_arm_and_the_tool_readout() -> None:
    server = start_server(0)
    view = StaticView(server, parse_sequence("H1-H4-L4"))
    try:
        assert [s.label for s in view.panel.sliders] == ["joint_1", "joint_2", "joint_3"]
        assert view.panel.sliders[0].min == -170.0 and view.panel.sliders[0].max == 170.0
        assert "H1-H4-L4" in view.panel.summary

        view.panel.sliders[1].value = 60.0
        wait_for(lambda: np.allclose(view.scene.q_rad, [0.0, np.radians(60.0), 0.0]), what="q")
        x, y, z = tool_trace(view.arm, [view.scene.q_rad])[0]
        assert f"({x:.3f}, {y:.3f}, {z:.3f}) m" in view.panel.message

        assert view.scene.joint_frame_positions_m is None
        view.panel.joint_frames.value = True
        frames = view.scene.joint_frame_positions_m
        assert frames is not None
        assert np.allclose(frames, joint_frames(view.arm, view.scene.q_rad)[0])
        view.panel.joint_frames.value = False
        assert view.scene.joint_frame_positions_m is None
    finally:
        view.close()
        server.stop()
