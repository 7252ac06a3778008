"""FollowJointTrajectory and CancelGoal as ros2-pyterfaces types, for pyzeros's service client.

Written from the released ``.action``/``.srv`` files with ros2-pyterfaces' own classes (its
types hash and serialize with its own code, not rosbags'), so that pyzeros, an rmw_zenoh
implementation no one here wrote, is the other side of the bridge's action.
"""

from dataclasses import dataclass, field

from ros2_pyterfaces.cyclone import idl
from ros2_pyterfaces.cyclone.builtin_interfaces.msg import Duration, Time
from ros2_pyterfaces.cyclone.idl import types
from ros2_pyterfaces.cyclone.trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
from ros2_pyterfaces.cyclone.unique_identifier_msgs.msg import UUID

FJT = "control_msgs/action/FollowJointTrajectory"


@dataclass
class JointTolerance(idl.IdlStruct, typename="control_msgs/msg/JointTolerance"):
    name: str = ""
    position: types.float64 = 0.0
    velocity: types.float64 = 0.0
    acceleration: types.float64 = 0.0


@dataclass
class JointComponentTolerance(idl.IdlStruct, typename="control_msgs/msg/JointComponentTolerance"):
    joint_name: str = ""
    component: types.uint16 = 0
    position: types.float64 = 0.0
    velocity: types.float64 = 0.0
    acceleration: types.float64 = 0.0


@dataclass
class Goal(idl.IdlStruct, typename=f"{FJT}_Goal"):
    trajectory: JointTrajectory = field(default_factory=JointTrajectory)
    multi_dof_trajectory: MultiDOFJointTrajectory = field(default_factory=MultiDOFJointTrajectory)
    path_tolerance: types.sequence[JointTolerance] = field(default_factory=list)
    component_path_tolerance: types.sequence[JointComponentTolerance] = field(default_factory=list)
    goal_tolerance: types.sequence[JointTolerance] = field(default_factory=list)
    component_goal_tolerance: types.sequence[JointComponentTolerance] = field(default_factory=list)
    goal_time_tolerance: Duration = field(default_factory=Duration)


@dataclass
class Result(idl.IdlStruct, typename=f"{FJT}_Result"):
    error_code: types.int32 = 0
    error_string: str = ""


@dataclass
class SendGoal_Request(idl.IdlStruct, typename=f"{FJT}_SendGoal_Request"):
    goal_id: UUID = field(default_factory=UUID)
    goal: Goal = field(default_factory=Goal)


@dataclass
class SendGoal_Response(idl.IdlStruct, typename=f"{FJT}_SendGoal_Response"):
    accepted: bool = False
    stamp: Time = field(default_factory=Time)


@dataclass
class GetResult_Request(idl.IdlStruct, typename=f"{FJT}_GetResult_Request"):
    goal_id: UUID = field(default_factory=UUID)


@dataclass
class GetResult_Response(idl.IdlStruct, typename=f"{FJT}_GetResult_Response"):
    status: types.int8 = 0
    result: Result = field(default_factory=Result)


@dataclass
class GoalInfo(idl.IdlStruct, typename="action_msgs/msg/GoalInfo"):
    goal_id: UUID = field(default_factory=UUID)
    stamp: Time = field(default_factory=Time)


@dataclass
class CancelGoal_Request(idl.IdlStruct, typename="action_msgs/srv/CancelGoal_Request"):
    goal_info: GoalInfo = field(default_factory=GoalInfo)


@dataclass
class CancelGoal_Response(idl.IdlStruct, typename="action_msgs/srv/CancelGoal_Response"):
    return_code: types.int8 = 0
    goals_canceling: types.sequence[GoalInfo] = field(default_factory=list)


SendGoal = idl.make_idl_service(SendGoal_Request, SendGoal_Response, typename=f"{FJT}_SendGoal")
GetResult = idl.make_idl_service(GetResult_Request, GetResult_Response, typename=f"{FJT}_GetResult")
CancelGoal = idl.make_idl_service(
    CancelGoal_Request, CancelGoal_Response, typename="action_msgs/srv/CancelGoal"
)
