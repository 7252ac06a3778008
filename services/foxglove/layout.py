"""The Foxglove layout shipped in ``layouts/moirs.json``, built with foxglove-sdk's layout API.

A 3-D panel that follows ``base_link`` and shows the arm (``foxglove/arm``) and the obstacles
(``foxglove/obstacles``), beside a plot of the joint angles and the bus status. Import it in
Foxglove (Layouts -> Import from file) and open a recording, or connect to ``moirs foxglove``.
``python -m services.foxglove.layout`` regenerates the file; a test checks it is current.
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

from common.fabric import keys
from services.foxglove.messages import topic

__all__ = ["LAYOUT_PATH", "layout_json"]

LAYOUT_PATH = Path(__file__).with_name("layouts") / "moirs.json"
ROOT_FRAME = "base_link"


def layout_json(robot: str = keys.DEFAULT_ROBOT, dof: int = 6) -> str:
    scene = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    three_d = fl.ThreeDeePanel(
        title="arm",
        config=fl.ThreeDeeConfig(
            follow_tf=ROOT_FRAME,
            layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=ROOT_FRAME)},
            topics={topic(robot, "arm"): scene, topic(robot, "obstacles"): scene},
        ),
    )
    plot = fl.PlotPanel(
        title="joint angles (rad)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    # Foxglove message paths quote a topic name that does not start with "/"
                    value=f'"{keys.bus_joint_states(robot)}".position[{i}]',
                    label=f"joint_{i + 1}",
                )
                for i in range(dof)
            ]
        ),
    )
    status = fl.RawMessagesPanel(
        title="bus status", config=fl.RawMessagesConfig(topic_path=keys.bus_status(robot))
    )
    right = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(proportion=2, content=plot), fl.SplitItem(content=status)],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            items=[fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(content=right)]
        )
    )
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


if __name__ == "__main__":
    LAYOUT_PATH.parent.mkdir(exist_ok=True)
    LAYOUT_PATH.write_text(layout_json())
    print(LAYOUT_PATH)
