"""``moirs view --sequence SEQ``: a model viewer with joint sliders, with no services running.

For a designer trying configurations (paper section 5.2): the URDF is built here from the
sequence, the sliders move the arm, and the panel shows where the tool is.
"""

from __future__ import annotations

import numpy as np
import viser
from numpy.typing import NDArray

from common.model.catalogue import Catalogue
from common.model.sequence import Sequence, format_sequence, model_id
from common.model.urdf import sequence_to_urdf
from viewer.model import ArmModel, tool_trace
from viewer.panel import Panel
from viewer.scene import ArmScene

__all__ = ["StaticView"]


class StaticView:
    """The arm of ``sequence`` in ``server``, moved by the panel's sliders."""

    def __init__(
        self, server: viser.ViserServer, sequence: Sequence, catalogue: Catalogue | None = None
    ) -> None:
        self.arm = ArmModel.from_urdf(sequence_to_urdf(sequence, catalogue=catalogue))
        self.scene = ArmScene(server)
        self.panel = Panel(server, live=False)
        self.scene.show_model(self.arm)
        self.panel.set_identity(format_sequence(sequence), model_id(sequence))
        self.panel.set_joints(self.arm)
        self.panel.on_joints(self._moved)
        frames = self.panel.joint_frames
        frames.on_update(lambda _event: setattr(self.scene, "show_joint_frames", frames.value))
        self._moved(np.zeros(self.arm.dof))

    def _moved(self, q_rad: NDArray[np.float64]) -> None:
        self.scene.set_q(q_rad)
        if self.arm.tool_frame_id is not None:
            x, y, z = tool_trace(self.arm, [q_rad])[0]
            self.panel.say(f"**Tool** at ({x:.3f}, {y:.3f}, {z:.3f}) m")

    def close(self) -> None:
        self.scene.close()
