"""Message schemas: good payloads round-trip, bad ones are rejected naming the value."""

from __future__ import annotations

import gc
import json
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.fabric.exceptions import MessageError
from common.fabric.messages import (
    ErrorReply,
    JointState,
    ModelInfo,
    PlanRequest,
    Plug,
    Scene,
    Sequence,
    Status,
    Stop,
    Trajectory,
    TrajectoryPoint,
    Unplug,
    message_type_for_key,
    record,
)
from common.fabric.validation import _max_depth, schema_names, schema_of

GOOD = {
    Sequence: {
        "sequence": "H1-L3(pivot=90,port=45)-L1",
        "model_id": "abc",
        "modules": [
            {
                "position": 1,
                "node_id": 1,
                "kind": "H",
                "unit": 1,
                "pivot": 0,
                "port": 0,
                "serial": "S1",
            },
            {
                "position": 2,
                "node_id": 2,
                "kind": "L",
                "unit": 3,
                "pivot": 90,
                "port": 45,
                "serial": "S2",
                "firmware": "1.2",
            },
        ],
    },
    ModelInfo: {
        "model_id": "abc",
        "dof": 2,
        "joint_names": ["j1", "j2"],
        "limits": [{"lower": -3.1, "upper": 3.1, "velocity": 1.2, "effort": 12}],
        "masses": [0.57, 0.357],
        "static_torque_margins": [2.1, 3.0],
        "future": 1,
    },
    Scene: {
        "obstacles": [
            {
                "name": "table",
                "shape": "box",
                "size": [1, 1, 0.1],
                "pose": {"position": [0, 0, -0.1]},
            },
            {
                "name": "post",
                "shape": "cylinder",
                "radius": 0.05,
                "length": 1,
                "pose": {"position": [0.4, 0, 0], "orientation": [0, 0, 0, 1]},
            },
            {
                "name": "ball",
                "shape": "sphere",
                "radius": 0.1,
                "pose": {"position": [0.3, 0.3, 0.3]},
            },
        ]
    },
    PlanRequest: {
        "goal": {"position": [0.3, 0, 0.2]},
        "seed": [0, 0, 0],
        "execute": True,
        "options": {"planner": "RRTConnect"},
    },
    Trajectory: {
        "model_id": "abc",
        "joint_names": ["j1"],
        "stats": {"duration_s": 1.0},
        "points": [
            {"t": 0.0, "q": [0], "v": [0], "a": [0]},
            {"t": 1.0, "q": [1], "v": [0], "a": [0]},
        ],
    },
    ErrorReply: {"error": {"kind": "unreachable", "message": "goal out of reach"}},
    JointState: {"stamp_ns": 1, "name": ["j1"], "position": [0.1], "velocity": [0.0], "effort": []},
    Status: {"state": "fault", "reason": "following error on joint 2", "model_id": ""},
    Plug: {"unit": "L4(port=30)"},
    Unplug: {"position": 3},
    Stop: {},
}


@pytest.mark.parametrize("cls", list(GOOD), ids=lambda c: c.__name__)
def test_good_payloads_round_trip_with_unknown_fields(cls) -> None:
    obj = GOOD[cls]
    message = cls.from_json(json.dumps(obj))
    assert json.loads(message.to_json()) == cls.from_dict(obj).to_dict()
    assert cls.from_json(message.to_json()) == message
    for key in obj:  # nothing of the public contract is dropped, known or not
        assert key in json.loads(message.to_json())


@pytest.mark.parametrize(
    ("cls", "payload", "needle"),
    [
        (JointState, {**GOOD[JointState], "position": ["x"]}, "'x' is not of type 'number'"),
        (JointState, {**GOOD[JointState], "position": [1, 2]}, "position has 2 values, expected 1"),
        (JointState, {**GOOD[JointState], "stamp_ns": 1.5}, "/stamp_ns"),
        (Status, {**GOOD[Status], "state": "dancing"}, "'dancing' is not one of"),
        (ErrorReply, {"error": {"kind": "oops", "message": ""}}, "'oops'"),
        (Unplug, {"position": 0}, "/position: 0 is less than the minimum of 1"),
        (Plug, {}, "'unit' is a required property"),
        (PlanRequest, {"goal": {"joints": [0], "position": [0, 0, 0]}}, "/goal"),
        (
            Scene,
            {
                "obstacles": [
                    {"name": "c", "shape": "cylinder", "radius": 1, "pose": {"position": [0, 0, 0]}}
                ]
            },
            "'length' is a required",
        ),
        (
            Trajectory,
            {
                **GOOD[Trajectory],
                "points": [
                    {"t": 1, "q": [0], "v": [0], "a": [0]},
                    {"t": 0.5, "q": [0], "v": [0], "a": [0]},
                ],
            },
            "t=0.5 s, before the previous",
        ),
        (
            Trajectory,
            {
                **GOOD[Trajectory],
                "points": [{"t": 0.1 * i, "q": [0], "v": [0], "a": [0]} for i in range(40)]
                + [{"t": 4.0, "q": [0], "v": [0, 1], "a": [0]}],
            },
            "point 40: v has 2 values, expected 1 (one per joint name)",
        ),
        (
            Sequence,
            {**GOOD[Sequence], "modules": [{**GOOD[Sequence]["modules"][0], "kind": "X"}]},
            "'X' is not one of ['H', 'L']",
        ),
    ],
)
def test_bad_payloads_name_the_value_and_the_expectation(cls, payload, needle) -> None:
    with pytest.raises(MessageError) as info:
        cls.from_json(json.dumps(payload))
    assert needle in str(info.value)
    assert cls.title() in str(info.value)


@pytest.mark.parametrize("raw", [b"not json", b"\xff\xfe", b'{"stamp_ns": NaN}', b"[1, 2]"])
def test_non_json_and_non_objects_are_rejected(raw: bytes) -> None:
    with pytest.raises(MessageError, match=r"moirs\.JointState"):
        JointState.from_json(raw)


def test_sending_validates_too() -> None:
    with pytest.raises(MessageError, match="'bogus'"):
        Status(state="bogus").to_json()
    with pytest.raises(MessageError, match="JSON"):
        JointState(0, ("j",), (float("nan"),), (), ()).to_json()


def test_schemas_are_versioned_draft_2020_12_with_ids() -> None:
    names = schema_names()
    assert {
        "sequence",
        "model_info",
        "scene",
        "plan_request",
        "trajectory",
        "error_reply",
        "joint_state",
        "status",
        "plug",
        "unplug",
        "stop",
        "liveliness",
    } <= set(names)
    for name in names:
        schema = schema_of(name)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["$id"] == f"urn:moirs:schema:{name}:{schema['version']}"


def test_key_to_message_type() -> None:
    assert message_type_for_key("moirs/arm/bus/joint_states") is JointState
    assert message_type_for_key("moirs/x/discovery/sequence") is Sequence
    assert message_type_for_key("moirs/arm/model/urdf") is None
    assert message_type_for_key("elsewhere/bus/status") is None


def test_joint_state_decoding_is_fast_enough_for_500_hz() -> None:
    raw = JointState(1, ("j1", "j2", "j3"), (0.1, 0.2, 0.3), (0, 0, 0), (0, 0, 0)).to_json()
    n = 2000
    # CPU time of this process: other processes on a busy machine do not count against it
    start = time.process_time()
    for _ in range(n):
        JointState.from_json(raw)
    per_message_s = (time.process_time() - start) / n
    assert per_message_s < 0.5e-3, f"{per_message_s * 1e6:.0f} us per joint state"


def test_docs_carry_the_current_schemas() -> None:
    from pathlib import Path

    from common.fabric.validation import schema_bytes

    doc = (Path(__file__).resolve().parents[2] / "docs" / "keys-and-messages.md").read_text()
    for name in schema_names():
        block = f"### `{name}.json`\n\n```json\n{schema_bytes(name).decode().rstrip()}\n```"
        assert block in doc, f"docs/keys-and-messages.md has a stale copy of {name}.json"


# -- hostile numbers, depth and size (issues 11 and 14) -------------------------------------
@pytest.mark.parametrize(
    ("cls", "raw", "path"),
    [
        (
            Trajectory,
            GOOD[Trajectory] | {"points": [{"t": "@", "q": [0], "v": [0], "a": [0]}]},
            "/points/0/t",
        ),
        (JointState, GOOD[JointState] | {"position": ["@"]}, "/position/0"),
        (PlanRequest, GOOD[PlanRequest] | {"goal": {"joints": [0, "@"]}}, "/goal/joints/1"),
        (
            Scene,
            {"obstacles": [GOOD[Scene]["obstacles"][0] | {"size": [1, "@", 1]}]},
            "/obstacles/0/size/1",
        ),
        (ModelInfo, GOOD[ModelInfo] | {"future": {"deep": "@"}}, "/future/deep"),
        (Unplug, {"position": "@"}, "/position"),
    ],
)
@pytest.mark.parametrize(
    "token", ["1e400", "-1e400", "1E+999", "1" + "0" * 400, "-" + "9" * 330 + ".5"]
)
def test_non_finite_numbers_are_rejected_naming_the_path(cls, raw, path, token) -> None:
    text = json.dumps(raw).replace('"@"', token)
    with pytest.raises(MessageError, match=f"at {path}: .* is not a finite number") as err:
        cls.from_json(text)
    assert len(str(err.value)) < 400


def test_finite_extremes_and_lookalikes_pass() -> None:
    state = JointState.from_json(
        '{"stamp_ns": 1, "name": ["e123", "j"], "position": [1e308, -1e-300], "velocity": [], "effort": []}'
    )
    assert state.position == (1e308, -1e-300) and state.name[0] == "e123"


@pytest.mark.parametrize("depth", [33, 100, 999, 10_000])
def test_deep_nesting_is_a_message_error(depth: int) -> None:
    body = {"goal": {"joints": [0.1]}, "options": {"x": "@"}}
    text = json.dumps(body).replace('"@"', "[" * depth + "]" * depth)
    with pytest.raises(MessageError, match="nest deeper than 32 levels"):
        PlanRequest.from_json(text)
    ok = json.dumps(body).replace('"@"', "[" * 20 + "]" * 20)  # 23 levels in all: fine
    assert PlanRequest.from_json(ok).options is not None


def test_brackets_inside_strings_do_not_count_as_depth() -> None:
    text = json.dumps({"reason": "[" * 100 + '\\"{' * 50})
    assert Stop.from_json(text).reason is not None


@pytest.mark.parametrize(
    "cls", [Plug, Unplug, Stop, JointState, Scene, Trajectory], ids=lambda c: c.__name__
)
def test_oversize_payloads_are_refused_before_decoding(cls) -> None:
    data = b"x" * (cls.MAX_BYTES + 1)  # not JSON either: the size is checked first
    with pytest.raises(
        MessageError, match=f"payload of {cls.MAX_BYTES + 1} bytes is over the limit"
    ):
        cls.from_json(data)


def test_a_huge_bad_value_gives_a_short_error() -> None:
    with pytest.raises(MessageError) as err:
        Status.from_json(json.dumps({"state": "s" * 50_000, "reason": "", "model_id": ""}))
    assert len(str(err.value)) < 600 and "characters in all" in str(err.value)


def test_a_10000_obstacle_scene_with_a_duplicate_is_refused_by_name() -> None:
    box = GOOD[Scene]["obstacles"][0]
    obstacles = [box | {"name": f"o{i}"} for i in range(10_000)] + [box | {"name": "o42"}]
    with pytest.raises(MessageError, match=r"\['o42'\] are not unique"):
        Scene.from_json(json.dumps({"obstacles": obstacles}))
    assert len(Scene.from_json(json.dumps({"obstacles": obstacles[:-1]})).obstacles) == 10_000


def _depth(value: object) -> int:
    if isinstance(value, dict):
        return 1 + max((_depth(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((_depth(v) for v in value), default=0)
    return 0


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(alphabet='[]{}"\\ab,:'),
    lambda children: (
        st.lists(children, max_size=4)
        | st.dictionaries(st.text(alphabet='[]{}"\\ab', max_size=3), children, max_size=4)
    ),
    max_leaves=40,
)


@settings(max_examples=400, deadline=None)
@given(_JSON)
def test_the_depth_check_counts_the_brackets_of_the_structure_only(value: object) -> None:
    # strings full of brackets, quotes and escapes: only the arrays and objects count
    data = json.dumps(value, ensure_ascii=False).encode()
    assert _max_depth(data) == _depth(value)


def test_the_depth_check_stops_at_its_cap() -> None:
    data = json.dumps({"a": [[[[[[[[1]]]]]]]], "b": {"c": [2]}}).encode()
    assert [_max_depth(data, cap) for cap in (None, 3, 9, 10)] == [9, 3, 9, 9]
    with pytest.raises(MessageError, match="deeper than 32"):
        JointState.from_json(b'{"x": ' + b"[" * 33 + b"]" * 33 + b"}")


def test_a_point_with_fields_of_its_own_keeps_them_beside_plain_points() -> None:
    points = [{"t": 0.1 * i, "q": [i], "v": [0], "a": [0]} for i in range(3)]
    points[1] = {**points[1], "note": {"why": "via"}}
    decoded = Trajectory.from_json(json.dumps({**GOOD[Trajectory], "points": points}))
    assert [p.extra for p in decoded.points] == [{}, {"note": {"why": "via"}}, {}]
    assert [p.q for p in decoded.points] == [(0,), (1,), (2,)]
    assert decoded.points[0] == TrajectoryPoint(0.0, (0,), (0,), (0,))
    assert decoded.to_dict()["points"] == points


def test_a_large_message_is_decoded_with_the_collector_paused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A plan reply's thousands of acyclic containers trigger no collection while it is
    decoded (collections cost more the larger the client's heap), one young one at most
    after; the collector's own state is left as it was."""
    n = 2_000
    data = Trajectory(
        "m",
        ("a", "b"),
        TrajectoryPoint.many(
            [0.01 * i for i in range(n)], [[0.0, 1.0]] * n, [[0.0, 0.0]] * n, [[0.0, 0.0]] * n
        ),
    ).to_json()
    collections: list[int] = []

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            collections.append(info["generation"])

    def decode() -> int:
        collections.clear()
        assert len(Trajectory.from_json(data).points) == n
        return len(collections)

    threshold = gc.get_threshold()
    gc.callbacks.append(on_gc)
    try:
        gc.set_threshold(100)  # a young collection every 100 allocations, while it is on
        paused = decode()
        assert gc.isenabled()
        monkeypatch.setattr(record, "_GC_PAUSE_BYTES", len(data) + 1)  # as before
        running = decode()
        assert paused <= 2 < 20 < running, (paused, running)
        monkeypatch.undo()
        gc.disable()
        decode()
        assert not gc.isenabled()  # a collector that was off stays off
    finally:
        gc.enable()
        gc.set_threshold(*threshold)
        gc.callbacks.remove(on_gc)
