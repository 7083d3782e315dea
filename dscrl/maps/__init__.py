"""dscrl.maps: map layouts, obstacle masks, ROS map files and differentiable signed distance fields.

Implements section 4-A-3 of the paper (eqs. 7-9): map image -> obstacle mask M
(:func:`extract_obstacle_mask`) -> signed distance field (:class:`SignedDistanceField`) -> the STL
predicate :class:`AvoidObstacles`. Random layouts for the paper's presets come from
:class:`LayoutGenerator`, batched maps for the envs and the planner from :class:`MapPool`, and real
maps from ROS map_server files (:func:`load_ros_map`). The pixel <-> world convention lives in
:mod:`dscrl.maps.transforms` only.
"""

from .layout import PRESETS, Circle, Layout, LayoutGenerator, Polygon, Preset, RotatedRectangle
from .pool import MapPool
from .sdf import SignedDistanceField
from .transforms import pixel_to_world, world_to_pixel

__all__ = [
    "Layout",
    "LayoutGenerator",
    "PRESETS",
    "Preset",
    "Circle",
    "RotatedRectangle",
    "Polygon",
    "MapPool",
    "SignedDistanceField",
    "AvoidObstacles",
    "extract_obstacle_mask",
    "load_ros_map",
    "save_ros_map",
    "world_to_pixel",
    "pixel_to_world",
]

_LAZY = {
    # AvoidObstacles imports dscrl.stl; the image and ROS modules pull in more OpenCV/YAML code.
    "AvoidObstacles": ("predicate", "AvoidObstacles"),
    "extract_obstacle_mask": ("image", "extract_obstacle_mask"),
    "render_map_image": ("image", "render_map_image"),
    "load_ros_map": ("ros", "load_ros_map"),
    "save_ros_map": ("ros", "save_ros_map"),
    "RosMap": ("ros", "RosMap"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
