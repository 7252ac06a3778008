"""The viewer's GUI panel: what the arm is, how the bus is, and joint sliders.

The panel only shows and asks; its owner decides what a slider or a button does
(:mod:`viewer.static` moves the arm, :mod:`viewer.live` sets a goal for the planner).
Sliders are in degrees, as people think of joint angles; callbacks get radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from common.fabric.messages import ModelInfo, Status
from viewer.model import ArmModel

__all__ = ["Panel", "format_margins", "format_summary"]

JointsCallback = Callable[[NDArray[np.float64]], None]


def _number(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _percent(value: Any) -> str:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return "-"
    return f"{value:.0%}" + (" ⚠" if value < 0 else "")


def _margin_row(name: str, value: Any) -> str:
    # Issue 3's info gives a record per joint (worst_torque_nm, margin_nominal = 1 - worst /
    # nominal, margin_peak, torque_ok...); older or other producers may give a bare number.
    if not isinstance(value, Mapping):
        return f"| {name} | {_number(value)} | | |"
    worst = value.get("worst_torque_nm")
    worst_text = f"{worst:.2f}" if isinstance(worst, int | float) else "-"
    return (
        f"| {value.get('joint', name)} | {worst_text} | {_percent(value.get('margin_nominal'))} "
        f"| {_percent(value.get('margin_peak'))} |"
    )


def format_margins(info: ModelInfo | None) -> str:
    """Markdown table of the static torque margins of ``info``, or a note that there are none."""
    if info is None:
        return "**Torque margins**: no model info for this arm yet"
    margins = info.static_torque_margins
    if not margins:
        return "**Torque margins**: not in the model info"
    rows = ["**Static torque margins**", ""]
    check = info.extra.get("torque_check")
    if isinstance(check, Mapping) and "ok_nominal" in check:
        verdict = "within nominal" if check["ok_nominal"] else "over nominal"
        if not check.get("ok_peak", True):
            verdict = "over peak"
        rows += [f"worst pose {verdict}", ""]
    rows += ["| joint | worst N·m | nominal | peak |", "|---|---|---|---|"]
    for i, value in enumerate(margins):
        name = info.joint_names[i] if i < len(info.joint_names) else f"#{i + 1}"
        rows.append(_margin_row(name, value))
    return "\n".join(rows)


def format_summary(
    sequence: str | None, model_id: str | None, status: Status | None, live: bool
) -> str:
    lines = [f"**Sequence** `{sequence}`" if sequence else "**Sequence** (none yet)"]
    lines.append(f"**Model id** `{model_id}`" if model_id else "**Model id** (none yet)")
    if live:
        if status is None:
            lines.append("**Bus** (no status yet)")
        else:
            reason = f": {status.reason}" if status.reason else ""
            lines.append(f"**Bus** {status.state}{reason}")
    return "  \n".join(lines)


class Panel:
    """The GUI of ``server``; ``live`` adds the planner buttons and the bus status."""

    def __init__(self, server: viser.ViserServer, *, live: bool) -> None:
        gui = server.gui
        # No share button: sharing opens a tunnel off this machine.
        gui.configure_theme(show_share_button=False, control_width="medium")
        self.live = live
        self._gui = gui
        self._sequence: str | None = None
        self._model_id: str | None = None
        self._status: Status | None = None
        self._summary = gui.add_markdown(format_summary(None, None, None, live))
        self._margins = gui.add_markdown(format_margins(None), visible=live)
        self.joint_frames = gui.add_checkbox("Joint frames", initial_value=False)
        self._folder = gui.add_folder("Goal (deg)" if live else "Joints (deg)")
        self.sliders: list[viser.GuiSliderHandle[float]] = []
        self._on_joints: JointsCallback | None = None
        self.plan_button: viser.GuiButtonHandle | None = None
        self.stop_button: viser.GuiButtonHandle | None = None
        if live:
            self.plan_button = gui.add_button("Plan and execute", icon=viser.Icon.PLAYER_PLAY)
            self.stop_button = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, color="red")
        self._message = gui.add_markdown("")

    # -- text ----------------------------------------------------------------------------------
    def set_identity(self, sequence: str | None, model_id: str | None) -> None:
        """Show which arm this is (None: not known yet)."""
        self._sequence, self._model_id = sequence, model_id
        self._refresh()

    def set_status(self, status: Status) -> None:
        self._status = status
        self._refresh()

    def set_info(self, info: ModelInfo | None) -> None:
        """Show the torque margins of ``info`` (None: no info for the arm shown)."""
        self._margins.content = format_margins(info)

    def say(self, text: str) -> None:
        """A one-line message under the buttons (last plan, a rejected payload...)."""
        self._message.content = text

    @property
    def summary(self) -> str:
        return self._summary.content

    @property
    def margins(self) -> str:
        return self._margins.content

    @property
    def message(self) -> str:
        return self._message.content

    def _refresh(self) -> None:
        self._summary.content = format_summary(
            self._sequence, self._model_id, self._status, self.live
        )

    # -- sliders -------------------------------------------------------------------------------
    def on_joints(self, callback: JointsCallback) -> None:
        """Call ``callback(q_rad)`` whenever a slider moves."""
        self._on_joints = callback

    def set_joints(self, arm: ArmModel | None, q_rad: NDArray[np.float64] | None = None) -> None:
        """One slider per joint of ``arm`` within its limits, at ``q_rad`` (zeros by default)."""
        for slider in self.sliders:
            slider.remove()
        self.sliders = []
        if arm is None:
            return
        q = np.zeros(arm.dof) if q_rad is None else np.asarray(q_rad, dtype=float)
        with self._folder:
            for i, name in enumerate(arm.joint_names):
                lo, hi = math.degrees(arm.lower_rad[i]), math.degrees(arm.upper_rad[i])
                value = float(np.clip(math.degrees(q[i]), lo, hi))
                slider = self._gui.add_slider(
                    name,
                    min=round(lo, 1),
                    max=round(hi, 1),
                    step=1.0,
                    initial_value=round(value, 1),
                )
                slider.on_update(self._moved)
                self.sliders.append(slider)

    def slider_q(self) -> NDArray[np.float64]:
        """The sliders' joint angles, in rad."""
        return np.radians([s.value for s in self.sliders])

    def _moved(self, _event: object) -> None:
        if self._on_joints is not None:
            self._on_joints(self.slider_q())
