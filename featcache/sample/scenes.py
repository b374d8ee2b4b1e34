"""Episode scripts: what happens in each sample episode, as pure functions of ``(seed, episode_index)`` and time.

Every episode is a small scripted manipulation: a gripper approaches one of a few coloured props, closes on it and
carries it (lift, push left or right, slide forward, pull back). State and action are smooth functions of time tied
to that motion, so a model trained on the frames has something real to predict. Drawing lives in ``render``; this
module only says where things are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ACTION_NAMES",
    "FINGER_HALF_THICKNESS",
    "RGB",
    "STATE_NAMES",
    "EpisodeScript",
    "GripperPose",
    "Prop",
    "action_vector",
    "episode_script",
    "frame_progress",
    "gripper_pose",
    "prop_position",
    "prop_yaw",
    "state_vector",
]

RGB = tuple[int, int, int]

STATE_NAMES = ("eef_x", "eef_y", "eef_z", "eef_roll", "eef_pitch", "eef_yaw", "finger_left", "finger_right")
ACTION_NAMES = ("delta_x", "delta_y", "delta_z", "delta_roll", "delta_pitch", "delta_yaw", "gripper")

# Metres and radians; world frame: x away from the robot, y to its left, z up, table top at z = 0.
_PROP_SLOTS = np.array([(x, y) for x in (-0.15, 0.0, 0.15) for y in (-0.12, 0.12)])
_SLOT_JITTER = 0.03
_PROPS_PER_SCENE = 3
_GRIPPER_HOME = np.array([-0.25, 0.0, 0.25])
_FINGER_TRAVEL = 0.03
FINGER_HALF_THICKNESS = 0.006

_COLORS: dict[str, RGB] = {
    "red": (215, 45, 40),
    "green": (45, 165, 75),
    "blue": (45, 85, 215),
    "yellow": (230, 195, 45),
}
_SHAPES = ("block", "cup")
# (instruction template, displacement of the prop over the episode)
_MOTIONS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("pick up the {color} {shape}", (0.0, 0.0, 0.12)),
    ("push the {color} {shape} to the left", (0.0, 0.15, 0.0)),
    ("push the {color} {shape} to the right", (0.0, -0.15, 0.0)),
    ("slide the {color} {shape} forward", (0.12, 0.0, 0.0)),
    ("pull the {color} {shape} toward the robot", (-0.12, 0.0, 0.0)),
)


@dataclass(frozen=True)
class Prop:
    color: RGB
    base: np.ndarray  # (N, 2) footprint polygon around the prop's centre
    height: float
    xy: np.ndarray
    yaw: float


@dataclass(frozen=True)
class EpisodeScript:
    task: str
    props: tuple[Prop, ...]
    target: int
    displacement: np.ndarray
    camera_azimuth: float
    camera_phases: np.ndarray


@dataclass(frozen=True)
class GripperPose:
    position: np.ndarray
    rpy: np.ndarray
    opening: float  # 1 open, 0 closed on the prop
    finger_offset: float  # distance of each finger's centre from the gripper's axis


def episode_script(seed: int, episode_index: int) -> EpisodeScript:
    """Draw one episode's scene and task from a generator seeded by both numbers, so episodes never share draws."""
    rng = np.random.default_rng([seed, episode_index])
    color_names = rng.choice(list(_COLORS), size=_PROPS_PER_SCENE, replace=False)
    slots = rng.choice(len(_PROP_SLOTS), size=_PROPS_PER_SCENE, replace=False)
    props = []
    shape_names = []
    for color_name, slot in zip(color_names, slots, strict=True):
        shape = _SHAPES[rng.integers(len(_SHAPES))]
        shape_names.append(shape)
        props.append(
            Prop(
                color=_COLORS[str(color_name)],
                base=_prop_footprint(shape, rng),
                height=float(rng.uniform(0.04, 0.07)),
                xy=_PROP_SLOTS[slot] + rng.uniform(-_SLOT_JITTER, _SLOT_JITTER, size=2),
                yaw=float(rng.uniform(-math.pi, math.pi)),
            )
        )
    target = int(rng.integers(_PROPS_PER_SCENE))
    template, displacement = _MOTIONS[rng.integers(len(_MOTIONS))]
    return EpisodeScript(
        task=template.format(color=color_names[target], shape=shape_names[target]),
        props=tuple(props),
        target=target,
        displacement=np.array(displacement),
        camera_azimuth=float(rng.uniform(-0.25, 0.25)),
        camera_phases=rng.uniform(0.0, 2 * math.pi, size=3),
    )


def _prop_footprint(shape: str, rng: np.random.Generator) -> np.ndarray:
    if shape == "cup":
        angles = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
        return float(rng.uniform(0.025, 0.035)) * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    half_x, half_y = rng.uniform(0.02, 0.035, size=2)
    return np.array([(half_x, half_y), (-half_x, half_y), (-half_x, -half_y), (half_x, -half_y)])


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def frame_progress(frame_index: int, length: int) -> float:
    """How far into its episode a frame is, 0 to 1, whatever the episode's length."""
    return frame_index / max(length - 1, 1)


@dataclass(frozen=True)
class _Phases:
    approach: float
    close: float
    carry: float


def _phases(progress: float) -> _Phases:
    return _Phases(
        approach=_smoothstep(progress / 0.45),
        close=_smoothstep((progress - 0.45) / 0.15),
        carry=_smoothstep((progress - 0.6) / 0.4),
    )


def prop_position(script: EpisodeScript, index: int, progress: float) -> np.ndarray:
    prop = script.props[index]
    position = np.array([prop.xy[0], prop.xy[1], 0.0])
    if index == script.target:
        position = position + _phases(progress).carry * script.displacement
    return position


def prop_yaw(script: EpisodeScript, index: int, progress: float) -> float:
    turn = _carry_turn(_phases(progress)) if index == script.target else 0.0
    return script.props[index].yaw + turn


def gripper_pose(script: EpisodeScript, progress: float) -> GripperPose:
    phases = _phases(progress)
    target = script.props[script.target]
    grasp_point = np.array([target.xy[0], target.xy[1], 0.6 * target.height])
    position = (1 - phases.approach) * _GRIPPER_HOME + phases.approach * grasp_point
    position = position + phases.carry * script.displacement
    rpy = np.array(
        [
            0.05 * math.sin(2 * math.pi * progress),
            0.15 * phases.approach,
            phases.approach * _grasp_yaw(target.yaw) + _carry_turn(phases),
        ]
    )
    opening = 1.0 - phases.close
    closed_offset = _grip_half_width(target) + FINGER_HALF_THICKNESS
    return GripperPose(
        position=position,
        rpy=rpy,
        opening=opening,
        finger_offset=closed_offset + _FINGER_TRAVEL * opening,
    )


def _carry_turn(phases: _Phases) -> float:
    return 0.3 * phases.carry


def _grasp_yaw(prop_yaw: float) -> float:
    # Fingers may close across either pair of faces; take the one nearest to the home orientation.
    return (prop_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def _grip_half_width(prop: Prop) -> float:
    """Half the prop's width along the direction the fingers close in."""
    relative_yaw = _grasp_yaw(prop.yaw) - prop.yaw
    closing_direction = np.array([-math.sin(relative_yaw), math.cos(relative_yaw)])
    return float(np.max(prop.base @ closing_direction))


def state_vector(pose: GripperPose) -> np.ndarray:
    """The ``observation.state`` of a frame, laid out as ``STATE_NAMES``."""
    return np.concatenate([pose.position, pose.rpy, [pose.finger_offset, -pose.finger_offset]]).astype(np.float32)


def action_vector(current: GripperPose, following: GripperPose) -> np.ndarray:
    """The ``action`` of a frame, laid out as ``ACTION_NAMES``: the step that leads to the next frame's pose."""
    gripper_command = 2.0 * following.opening - 1.0
    return np.concatenate(
        [following.position - current.position, following.rpy - current.rpy, [gripper_command]]
    ).astype(np.float32)
