"""The message types rosidl derives from ``.srv`` and ``.action`` files, for rosbags' typestore.

rosbags parses ``.msg`` text; a service or an action is, on the wire, a set of messages that
rosidl generates from the file (REP 2011 and rosidl's ``action`` and ``srv`` templates):

- ``pkg/srv/S``: ``S_Request``, ``S_Response``, ``S_Event`` (``service_msgs/ServiceEventInfo
  info``, ``S_Request[<=1] request``, ``S_Response[<=1] response``) and ``S`` itself, whose
  fields ``request_message``, ``response_message``, ``event_message`` give the service its
  type hash (the one in rmw_zenoh's key expressions);
- ``pkg/action/A``: ``A_Goal``, ``A_Result``, ``A_Feedback``; the services ``A_SendGoal``
  (``goal_id``, ``goal`` -> ``accepted``, ``stamp``) and ``A_GetResult`` (``goal_id`` ->
  ``status``, ``result``); the message ``A_FeedbackMessage`` (``goal_id``, ``feedback``).

rosbags names every type outside ``msg/`` ``pkg/srv/msg/S``; the names here are rosidl's.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from rosbags.typesys import get_types_from_msg

__all__ = ["action_texts", "file_texts", "parse", "service_texts", "split_sections"]

Typesdict = dict[str, Any]

_ROSBAGS_NAME = re.compile(r"/(srv|action)/msg/")
_SEPARATOR = re.compile(r"^---[ \t]*$", re.MULTILINE)
UUID = "unique_identifier_msgs/msg/UUID"


def _rosidl_name(value: Any) -> Any:
    if isinstance(value, str):
        return _ROSBAGS_NAME.sub(r"/\1/", value)
    if isinstance(value, tuple):
        return tuple(_rosidl_name(v) for v in value)
    if isinstance(value, list):
        return [_rosidl_name(v) for v in value]
    return value


def _parse(text: str, name: str) -> Typesdict:
    # Parsed as pkg/msg/Name, so that a relative type in a .srv or .action (``GoalInfo``)
    # means pkg/msg/GoalInfo, as in rosidl; then renamed to what it is.
    package, _, base = name.split("/")
    alias = f"{package}/msg/{base}"
    return {
        (name if typ == alias else _rosidl_name(typ)): (consts, _rosidl_name(fields))
        for typ, (consts, fields) in get_types_from_msg(text, alias).items()
    }


def split_sections(text: str, n: int, path: str) -> list[str]:
    """The ``---``-separated sections of a ``.srv`` (2) or ``.action`` (3) file."""
    sections = _SEPARATOR.split(text)
    if len(sections) != n:
        raise ValueError(f"{path}: expected {n} sections separated by '---', got {len(sections)}")
    return sections


def service_texts(name: str, request: str, response: str) -> dict[str, str]:
    """``{type: .msg text}`` of the service ``name`` (``pkg/srv/S``, ``pkg/action/A_SendGoal``)."""
    return {
        f"{name}_Request": request,
        f"{name}_Response": response,
        f"{name}_Event": "service_msgs/msg/ServiceEventInfo info\n"
        f"{name}_Request[<=1] request\n{name}_Response[<=1] response\n",
        name: f"{name}_Request request_message\n{name}_Response response_message\n"
        f"{name}_Event event_message\n",
    }


def action_texts(name: str, goal: str, result: str, feedback: str) -> dict[str, str]:
    """``{type: .msg text}`` of every message of the action ``name`` (``pkg/action/A``)."""
    return {
        f"{name}_Goal": goal,
        f"{name}_Result": result,
        f"{name}_Feedback": feedback,
        **service_texts(
            f"{name}_SendGoal",
            f"{UUID} goal_id\n{name}_Goal goal\n",
            "bool accepted\nbuiltin_interfaces/msg/Time stamp\n",
        ),
        **service_texts(
            f"{name}_GetResult", f"{UUID} goal_id\n", f"int8 status\n{name}_Result result\n"
        ),
        f"{name}_FeedbackMessage": f"{UUID} goal_id\n{name}_Feedback feedback\n",
    }


def file_texts(root: Path, relative: str) -> dict[str, str]:
    """``{type: .msg text}`` of one file, ``<pkg>/<msg|srv|action>/<Name>.<ext>`` under ``root``."""
    path = root / relative
    package, kind, _ = Path(relative).parts
    name = f"{package}/{kind}/{path.stem}"
    text = path.read_text()
    if kind == "msg":
        return {name: text}
    if kind == "srv":
        return service_texts(name, *split_sections(text, 2, relative))
    if kind == "action":
        return action_texts(name, *split_sections(text, 3, relative))
    raise ValueError(f"{relative}: expected <package>/msg|srv|action/<Name>, got kind {kind!r}")


def parse(texts: dict[str, str]) -> Typesdict:
    """rosbags parse trees of ``{type: .msg text}``, under rosidl's names."""
    types: Typesdict = {}
    for name, text in texts.items():
        types |= _parse(text, name)
    return types
