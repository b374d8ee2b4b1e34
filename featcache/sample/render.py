"""A small 3-D rasteriser that draws a scripted scene as camera frames, with OpenCV polygon fills only.

Flat-shaded convex solids sorted far to near (painter's algorithm) and filled with anti-aliased sub-pixel polygons
are enough for a tabletop of a few props: frames look like a scene, not noise, and depend on nothing but the
script and time, so the same seed always draws the same pixels. External cameras drift slightly during an episode;
a camera whose key names a wrist rides on the gripper.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from featcache.sample.scenes import (
    FINGER_HALF_THICKNESS,
    RGB,
    EpisodeScript,
    GripperPose,
    prop_position,
    prop_yaw,
)

__all__ = ["background_frame", "render_cameras"]

# Metres and radians, in the world frame of ``scenes``.
_TABLE_HALF_EXTENT = (0.45, 0.35)
_TABLE_THICKNESS = 0.05
_TILE = 0.1
_SHOULDER = np.array([-0.55, 0.0, 0.45])
_NEAR_PLANE = 0.01
_FOCAL_PER_WIDTH = 0.9
_LIGHT = np.array([0.3, 0.4, 0.85]) / np.linalg.norm([0.3, 0.4, 0.85])
_AMBIENT = 0.35
_SUBPIXEL_BITS = 4

_TABLE_COLORS = ((188, 150, 108), (160, 122, 84))
_SKY_COLORS = ((205, 212, 222), (120, 124, 132))
_GRIPPER_COLOR = (70, 72, 78)
_ARM_COLOR = (150, 152, 160)


@dataclass(frozen=True)
class _Solid:
    faces: tuple[np.ndarray, ...]  # world-space polygons, each (N, 3)
    normals: tuple[np.ndarray, ...]
    color: RGB
    centroid: np.ndarray


@dataclass(frozen=True)
class _View:
    eye: np.ndarray
    rotation: np.ndarray  # rows: camera right, down, forward (OpenCV convention)
    focal: float
    center: np.ndarray


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_rpy(rpy: np.ndarray) -> np.ndarray:
    roll, pitch, yaw = rpy
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return _rotation_z(yaw) @ ry @ rx


def _prism(base: np.ndarray, length: float, frame: np.ndarray, origin: np.ndarray, color: RGB) -> _Solid:
    """Extrude a convex counter-clockwise ``base`` polygon along the third axis of ``frame``."""
    bottom = np.column_stack([base, np.zeros(len(base))]) @ frame.T + origin
    top = bottom + length * frame[:, 2]
    sides = [
        np.array([bottom[i], bottom[(i + 1) % len(base)], top[(i + 1) % len(base)], top[i]]) for i in range(len(base))
    ]
    faces = (top, bottom[::-1], *sides)
    centroid = 0.5 * (bottom.mean(axis=0) + top.mean(axis=0))
    return _Solid(
        faces=faces, normals=tuple(_outward_normal(f, centroid) for f in faces), color=color, centroid=centroid
    )


def _outward_normal(face: np.ndarray, solid_centroid: np.ndarray) -> np.ndarray:
    normal = np.cross(face[1] - face[0], face[2] - face[0])
    normal /= np.linalg.norm(normal)
    return normal if np.dot(normal, face.mean(axis=0) - solid_centroid) > 0 else -normal


def _box(half_extents: Sequence[float], rotation: np.ndarray, center: np.ndarray, color: RGB) -> _Solid:
    half_x, half_y, half_z = half_extents
    base = np.array([(half_x, half_y), (-half_x, half_y), (-half_x, -half_y), (half_x, -half_y)])
    return _prism(base, 2 * half_z, rotation, center - half_z * rotation[:, 2], color)


def _beam(start: np.ndarray, end: np.ndarray, half_width: float, color: RGB) -> _Solid:
    axis = (end - start) / np.linalg.norm(end - start)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([1.0, 0.0, 0.0])
    frame = np.column_stack([side, np.cross(axis, side), axis])
    base = half_width * np.array([(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)])
    return _prism(base, float(np.linalg.norm(end - start)), frame, start, color)


def _look_at(eye: np.ndarray, target: np.ndarray, image_size: tuple[int, int]) -> _View:
    height, width = image_size
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return _View(
        eye=eye,
        rotation=np.stack([right, down, forward]),
        focal=_FOCAL_PER_WIDTH * width,
        center=np.array([width / 2, height / 2]),
    )


def _scene_view(script: EpisodeScript, ordinal: int, progress: float, image_size: tuple[int, int]) -> _View:
    """An external camera that orbits and bobs a little during the episode, like a hand-held one."""
    phase_azimuth, phase_elevation, phase_radius = script.camera_phases
    wave = 2 * math.pi * progress
    azimuth = (
        2.4 + 1.1 * ordinal + script.camera_azimuth + 0.05 * math.sin(0.8 * wave + phase_azimuth) + 0.06 * progress
    )
    elevation = 0.8 + 0.03 * math.sin(1.1 * wave + phase_elevation)
    radius = 0.72 + 0.03 * math.sin(0.9 * wave + phase_radius)
    target = np.array([0.0, 0.0, 0.03])
    direction = np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )
    return _look_at(target + radius * direction, target, image_size)


def _wrist_view(pose: GripperPose, image_size: tuple[int, int]) -> _View:
    heading = _rotation_z(pose.rpy[2])
    eye = pose.position + heading @ np.array([-0.10, 0.0, 0.13])
    return _look_at(eye, pose.position + heading @ np.array([0.12, 0.0, -0.05]), image_size)


def _clip_to_near_plane(points: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z = near, so polygons reaching behind a close camera still draw correctly."""
    if points[:, 2].min() >= _NEAR_PLANE:
        return points
    clipped = []
    for current, following in zip(points, np.roll(points, -1, axis=0), strict=True):
        current_in, following_in = current[2] >= _NEAR_PLANE, following[2] >= _NEAR_PLANE
        if current_in:
            clipped.append(current)
        if current_in != following_in:
            t = (_NEAR_PLANE - current[2]) / (following[2] - current[2])
            clipped.append(current + t * (following - current))
    return np.array(clipped)


def _fill(image: np.ndarray, view: _View, polygon: np.ndarray, color: np.ndarray) -> None:
    camera_points = _clip_to_near_plane((polygon - view.eye) @ view.rotation.T)
    if len(camera_points) < 3:
        return
    pixels = view.focal * camera_points[:, :2] / camera_points[:, 2:3] + view.center
    fixed_point = np.round(pixels * (1 << _SUBPIXEL_BITS)).astype(np.int32)
    cv2.fillPoly(image, [fixed_point], color.tolist(), lineType=cv2.LINE_AA, shift=_SUBPIXEL_BITS)


def _shaded(color: RGB, normal: np.ndarray) -> np.ndarray:
    return np.clip(np.array(color) * (_AMBIENT + (1 - _AMBIENT) * max(0.0, float(normal @ _LIGHT))), 0, 255)


def _draw_solid(image: np.ndarray, view: _View, solid: _Solid) -> None:
    for face, normal in zip(solid.faces, solid.normals, strict=True):
        if np.dot(normal, view.eye - face[0]) > 0:  # back faces of a convex solid are hidden
            _fill(image, view, face, _shaded(solid.color, normal))


def background_frame(image_size: tuple[int, int]) -> np.ndarray:
    """The sky gradient every frame starts from; made once per dataset, since all its frames share the size."""
    height, width = image_size
    blend = np.linspace(0.0, 1.0, height)[:, None, None]
    top, bottom = (np.array(c, dtype=np.float64) for c in _SKY_COLORS)
    column = (1 - blend) * top + blend * bottom
    return np.ascontiguousarray(np.broadcast_to(column, (height, width, 3)).round().astype(np.uint8))


def _table_solid() -> _Solid:
    half_x, half_y = _TABLE_HALF_EXTENT
    center = np.array([0.0, 0.0, -_TABLE_THICKNESS / 2])
    return _box((half_x, half_y, _TABLE_THICKNESS / 2), np.eye(3), center, _TABLE_COLORS[0])


def _dark_tiles() -> list[np.ndarray]:
    half_x, half_y = _TABLE_HALF_EXTENT
    tiles = []
    for x in np.arange(-half_x, half_x - 1e-9, _TILE):
        for y in np.arange(-half_y, half_y - 1e-9, _TILE):
            if round((x + half_x) / _TILE + (y + half_y) / _TILE) % 2:
                x1, y1 = min(x + _TILE, half_x), min(y + _TILE, half_y)
                tiles.append(np.array([(x, y, 0.0), (x1, y, 0.0), (x1, y1, 0.0), (x, y1, 0.0)]))
    return tiles


_TABLE = _table_solid()
_DARK_TILES = _dark_tiles()
_DARK_TILE_COLOR = _shaded(_TABLE_COLORS[1], np.array([0.0, 0.0, 1.0]))


def _draw_table(image: np.ndarray, view: _View) -> None:
    _draw_solid(image, view, _TABLE)
    for tile in _DARK_TILES:
        _fill(image, view, tile, _DARK_TILE_COLOR)


def _draw_shadow(image: np.ndarray, view: _View, footprint: np.ndarray, height_above_table: float) -> None:
    # A shadow that shrinks and fades as its caster rises is what makes a lift readable in a 2-D frame.
    center = footprint.mean(axis=0)
    spread = 1.25 / (1.0 + 4.0 * height_above_table)
    darkness = 0.55 + 0.35 * min(1.0, 4.0 * height_above_table)
    polygon = np.column_stack([center + spread * (footprint - center), np.full(len(footprint), 1e-4)])
    _fill(image, view, polygon, np.array(_TABLE_COLORS[0]) * darkness)


def _draw_shadows(image: np.ndarray, view: _View, script: EpisodeScript, progress: float, pose: GripperPose) -> None:
    for index, prop in enumerate(script.props):
        position = prop_position(script, index, progress)
        yaw = prop_yaw(script, index, progress)
        _draw_shadow(image, view, prop.base @ _rotation_z(yaw)[:2, :2].T + position[:2], position[2])
    gripper_footprint = pose.position[:2] + 0.03 * _unit_circle(10)
    _draw_shadow(image, view, gripper_footprint, pose.position[2])


def _unit_circle(points: int) -> np.ndarray:
    angles = np.linspace(0.0, 2 * math.pi, points, endpoint=False)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _prop_solids(script: EpisodeScript, progress: float) -> list[_Solid]:
    return [
        _prism(
            prop.base,
            prop.height,
            _rotation_z(prop_yaw(script, index, progress)),
            prop_position(script, index, progress),
            prop.color,
        )
        for index, prop in enumerate(script.props)
    ]


def _finger_solids(pose: GripperPose) -> list[_Solid]:
    rotation = _rotation_rpy(pose.rpy)
    half_extents = (0.012, FINGER_HALF_THICKNESS, 0.03)
    return [
        _box(
            half_extents,
            rotation,
            pose.position + rotation @ np.array([0.0, side * pose.finger_offset, 0.01]),
            _GRIPPER_COLOR,
        )
        for side in (1.0, -1.0)
    ]


def _arm_solids(pose: GripperPose) -> list[_Solid]:
    rotation = _rotation_rpy(pose.rpy)
    palm_center = pose.position + rotation @ np.array([0.0, 0.0, 0.05])
    palm = _box((0.02, 0.05, 0.012), rotation, palm_center, _GRIPPER_COLOR)
    return [palm, _beam(palm_center + rotation @ np.array([0.0, 0.0, 0.01]), _SHOULDER, 0.018, _ARM_COLOR)]


def _is_wrist_camera(key: str) -> bool:
    return "wrist" in key.rsplit(".", 1)[-1]


def render_cameras(
    script: EpisodeScript,
    progress: float,
    pose: GripperPose,
    camera_keys: Sequence[str],
    background: np.ndarray,
) -> dict[str, np.ndarray]:
    """One RGB frame per camera key at ``progress``, each drawn over a copy of ``background`` (which sets the size).

    A key whose last dot-separated part contains ``wrist`` gets the wrist-mounted view; every other key gets an
    external view of its own, placed by the key's position among the external keys.
    """
    height, width = background.shape[:2]
    image_size = (height, width)
    props_and_fingers = _prop_solids(script, progress) + _finger_solids(pose)
    scene_solids = props_and_fingers + _arm_solids(pose)
    scene_keys = [key for key in camera_keys if not _is_wrist_camera(key)]
    frames = {}
    for key in camera_keys:
        if _is_wrist_camera(key):
            # The wrist camera rides on the palm: it sees the fingers but not the palm or the arm behind it.
            view, solids = _wrist_view(pose, image_size), props_and_fingers
        else:
            view, solids = _scene_view(script, scene_keys.index(key), progress, image_size), scene_solids
        frames[key] = _render(view, script, progress, pose, solids, background)
    return frames


def _render(
    view: _View,
    script: EpisodeScript,
    progress: float,
    pose: GripperPose,
    solids: list[_Solid],
    background: np.ndarray,
) -> np.ndarray:
    image = background.copy()
    _draw_table(image, view)
    _draw_shadows(image, view, script, progress, pose)
    for solid in sorted(solids, key=lambda solid: -float(np.linalg.norm(solid.centroid - view.eye))):
        _draw_solid(image, view, solid)
    return image
