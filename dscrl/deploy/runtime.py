"""The robot-side runtime of an exported pair: map, pose and LiDAR scan in, velocity command out.

:class:`PolicyRuntime` runs the pair ``dscrl export`` wrote (``deploy.json`` beside
``planner_map.onnx``, ``planner.onnx`` and ``controller.onnx``, or the ``.pt2`` files of ``--format
torch``) the way the simulator's plan-following loop runs it (paper section 4-C;
:class:`dscrl.collectors.PlanFollowTransform`):

1. a map (a ROS ``map_server`` YAML + image, or an occupancy array with its extent) becomes the
   planner's square obstacle mask and its signed distance field (eq. 7);
2. :meth:`PolicyRuntime.replan` plans ``tau = (g_0..g_T)`` from the robot's position (eq. 6); what
   the plan reads of the map is computed once per map (:class:`ExportedPair`);
3. every control period :meth:`PolicyRuntime.command` takes the pose and the scan, advances to the
   next subgoal when the current one is within the goal radius, and returns the controller's mean
   action as ``(linear m/s, angular rad/s)``; once ``g_T`` is reached, or a subgoal's step budget
   runs out, it returns zero and says so in :attr:`PolicyRuntime.status`.

The task spec (a task name, or STL text with its regions; ``dscrl.stl.parse``) gives phi of the
plan (:attr:`PolicyRuntime.plan_robustness`) and of the executed trajectory at the plan's clock
(:meth:`PolicyRuntime.executed_robustness`). Dependencies: numpy, OpenCV and torch (maps, SDF and
phi), plus onnxruntime for ONNX files; no torchrl, tensordict or gymnasium.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ExportedPair", "DeployedMap", "PolicyRuntime", "scan_to_beams"]


# ----------------------------------------------------------------------------- the exported files
class ExportedPair:
    """The planner and controller of an export folder, run by onnxruntime (``.onnx``) or torch (``.pt2``).

    The planner is two graphs: ``planner_map`` (what a plan reads of its map: the encoder's
    cross-attention keys and values, the probe's images, the SDF's field) and ``planner`` (those,
    the extent and the start -> the plan). :meth:`plan` keeps the last map's ``planner_map``
    outputs and runs only ``planner`` while the map's arrays stay equal (compared by value, so a
    map changed in place is a new map), which is what a robot replanning on its map does.

    Args:
        folder: what ``dscrl export`` wrote (``deploy.json`` and the model files).
        threads: intra-op threads of the backend (1: what a robot's control loop gets).
    """

    PARTS = ("planner_map", "planner", "controller")

    def __init__(self, folder: str | Path, threads: int = 1):
        folder = Path(folder)
        meta_path = folder / "deploy.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{folder} holds no deploy.json: pass a folder written by `dscrl export`")
        self.meta = json.loads(meta_path.read_text())
        if "planner_map" not in self.meta:
            raise ValueError(f"{meta_path} names no planner_map graph: it was written by an older `dscrl export`; "
                             "export the run again")
        self.format = self.meta["format"]
        self.inputs = {part: [spec["name"] for spec in self.meta[part]["inputs"]] for part in self.PARTS}
        self.map_outputs = [spec["name"] for spec in self.meta["planner_map"]["outputs"]]
        self.controller_inputs = self.inputs["controller"]
        files = [folder / self.meta[part]["file"] for part in self.PARTS]
        for path in files:
            if not path.exists():
                raise FileNotFoundError(f"{path} is missing: deploy.json names it")
        if self.format == "onnx":
            try:
                import onnxruntime as ort
            except ImportError:
                raise ImportError("running ONNX files needs onnxruntime: pip install 'dscrl[deploy]'") from None
            options = ort.SessionOptions()
            options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
            sessions = [ort.InferenceSession(str(p), options, providers=["CPUExecutionProvider"]) for p in files]
        elif self.format == "torch":
            import torch

            torch.set_num_threads(int(threads))
            sessions = [torch.export.load(str(p)).module() for p in files]
        else:
            raise ValueError(f"deploy.json's format is {self.format!r}; expected 'onnx' or 'torch'")
        self._sessions = dict(zip(self.PARTS, sessions))
        self._map_key, self._map_tensors = None, None

    def _run(self, part: str, arrays) -> list[np.ndarray]:
        names = self.inputs[part]
        arrays = [np.ascontiguousarray(a, dtype=np.float32) for a in arrays]
        session = self._sessions[part]
        if self.format == "onnx":
            return session.run(None, dict(zip(names, arrays)))
        import torch

        with torch.no_grad():
            out = session(*(torch.from_numpy(a) for a in arrays))
        return [t.numpy() for t in (out if isinstance(out, (tuple, list)) else (out,))]

    def map_tensors(self, mask: np.ndarray, sdf: np.ndarray, extent) -> dict[str, np.ndarray]:
        """The ``planner_map`` outputs of one map ``mask``/``sdf`` ``[S, S]`` over ``extent``
        (``{name: array}``, batch 1): those of the last map when its arrays are equal to these."""
        arrays = [np.asarray(a, dtype=np.float32)[None] for a in (mask, sdf, extent)]
        key = self._map_key
        if key is None or not all(np.array_equal(a, b) for a, b in zip(arrays, key)):
            tensors = dict(zip(self.map_outputs, self._run("planner_map", arrays)))
            # copies: an array the caller changes in place must not change the key with it
            self._map_key, self._map_tensors = [a.copy() for a in arrays], tensors
        return self._map_tensors

    def forget_map(self) -> None:
        """Drop the kept ``planner_map`` outputs: the next :meth:`plan` reads its map afresh."""
        self._map_key, self._map_tensors = None, None

    def plan(self, mask: np.ndarray, sdf: np.ndarray, extent, x0) -> np.ndarray:
        """The deterministic plan ``[T+1, 2]`` (metres) on one map ``mask``/``sdf`` ``[S, S]`` from ``x0``."""
        feeds = {**self.map_tensors(mask, sdf, extent), "extent": np.asarray(extent)[None], "x0": np.asarray(x0)[None]}
        return self._run("planner", [feeds[name] for name in self.inputs["planner"]])[0][0]

    def act(self, inputs: dict) -> np.ndarray:
        """The mean action ``[2]`` (fractions of the top speeds) for the controller's named inputs."""
        missing = set(self.controller_inputs) - set(inputs)
        if missing:
            raise ValueError(f"the controller needs the inputs {sorted(missing)} too (it takes {self.controller_inputs})")
        arrays = [np.asarray(inputs[name]).reshape(1, -1) for name in self.controller_inputs]
        return self._run("controller", arrays)[0][0]


# ----------------------------------------------------------------------------- the map
@dataclass(frozen=True)
class DeployedMap:
    """The planner's view of a map: a square obstacle mask ``[S, S]`` (True = obstacle), its extent
    (metres, square cells) and signed distance field (metres, eq. 7)."""

    mask: np.ndarray
    extent: tuple[float, float, float, float]
    sdf: np.ndarray

    @classmethod
    def from_occupancy(cls, mask, extent, side: int) -> "DeployedMap":
        """An obstacle mask ``[H, W]`` over ``extent`` -> the ``side x side`` grid the planner was
        trained on: padded to a square with obstacle (right and bottom; the world frame stays), then
        resampled, a cell an obstacle when any part of it is."""
        from dscrl.maps import SignedDistanceField
        from dscrl.maps.sdf import as_mask_batch
        from dscrl.maps.transforms import check_extent, check_square_cells

        mask = as_mask_batch(mask)[0]
        extent = tuple(float(v) for v in check_extent(extent))
        cell = check_square_cells(extent, mask.shape)
        height, width = mask.shape
        if height != width:
            size = max(height, width)
            padded = np.ones((size, size), dtype=bool)
            padded[:height, :width] = mask
            xmin, _, _, ymax = extent
            mask, extent = padded, (xmin, ymax - size * cell, xmin + size * cell, ymax)
        if mask.shape[0] != side:
            import cv2

            shrink = mask.shape[0] > side
            resized = cv2.resize(mask.astype(np.float32), (side, side),
                                 interpolation=cv2.INTER_AREA if shrink else cv2.INTER_NEAREST)
            mask = resized > (1e-6 if shrink else 0.5)
        if mask.all():
            raise ValueError("the map has no free cell at the planner's resolution")
        sdf = SignedDistanceField(mask, extent).field.reshape(side, side).numpy().astype(np.float32)
        return cls(mask=mask, extent=extent, sdf=sdf)

    @classmethod
    def from_ros(cls, yaml_path: str | Path, side: int, crop_margin: int = 2) -> "DeployedMap":
        """A ROS ``map_server`` map (``dscrl.maps.load_ros_map``), cut to its explored arena
        (:meth:`~dscrl.maps.ros.RosMap.crop_to_arena`), then :meth:`from_occupancy`."""
        from dscrl.maps import load_ros_map

        ros = load_ros_map(yaml_path).crop_to_arena(margin=crop_margin)
        return cls.from_occupancy(ros.mask, ros.extent, side)

    def clearance(self, point) -> float:
        """Signed distance (metres) of ``point`` to the nearest obstacle or the arena's wall."""
        from dscrl.maps import SignedDistanceField
        import torch

        field = SignedDistanceField(self.mask, self.extent)
        return float(field(torch.as_tensor(np.asarray(point, dtype=np.float32)).view(1, 2))[0])


def scan_to_beams(ranges, num_beams: int, max_range: float, angle_min: float = 0.0,
                  angle_increment: float | None = None) -> np.ndarray:
    """A LiDAR scan (``sensor_msgs/LaserScan``'s ``ranges``, ``angle_min``, ``angle_increment``; radians
    in the robot frame, counter-clockwise) -> the ``num_beams`` ranges the controller reads, beam ``k``
    at ``2 pi k / num_beams``: the ray nearest that angle, ``max_range`` where there is none (a
    partial scan), no return (``inf``, NaN, 0) or a longer one."""
    ranges = np.asarray(ranges, dtype=np.float32).reshape(-1)
    if ranges.size == 0:
        raise ValueError("the scan has no ranges")
    increment = 2 * math.pi / ranges.size if angle_increment is None else float(angle_increment)
    if not increment > 0:
        raise ValueError(f"angle_increment must be > 0 radians, got {angle_increment!r}")
    wanted = 2 * math.pi * np.arange(num_beams) / num_beams
    offset = np.mod(wanted - angle_min, 2 * math.pi)
    index = np.rint(offset / increment).astype(np.int64)
    full_turn = ranges.size * increment >= 2 * math.pi - 1e-6
    if full_turn:
        index %= ranges.size
    covered = index < ranges.size
    beams = np.full(num_beams, max_range, dtype=np.float32)
    beams[covered] = ranges[index[covered]]
    invalid = ~np.isfinite(beams) | (beams <= 0)
    beams[invalid] = max_range
    return np.minimum(beams, np.float32(max_range))


# ----------------------------------------------------------------------------- the task
class _Spec:
    """phi with ``avoid`` bound to the map's SDF minus the robot radius (dscrl.tasks.Task.robustness)."""

    def __init__(self, formula, robot_radius: float, horizon: int):
        self.formula, self.robot_radius, self.horizon = formula, float(robot_radius), int(horizon)
        self._world, self._avoid = None, None

    def robustness(self, path: np.ndarray, world: DeployedMap) -> float:
        import torch

        from dscrl.maps import AvoidObstacles, SignedDistanceField

        if world is not self._world:  # the SDF's distance transform once per map, not per replan
            self._avoid = AvoidObstacles(SignedDistanceField(world.mask, world.extent), margin=self.robot_radius)
            self._world = world
        points = torch.as_tensor(np.asarray(path, dtype=np.float32))[None]
        return float(self.formula.robustness(points, semantics="exact", predicates={"avoid": self._avoid})[0])


def _make_spec(task, regions, meta) -> _Spec | None:
    horizon = int(meta["task"]["horizon"])
    radius = float(meta["robot"]["radius"])
    if task is None and regions is None:
        task = meta["task"]["name"]
    if task is None:
        raise ValueError("regions need the spec text they name: pass task='F[0,20] A & G[0,60] avoid' with them")
    from dscrl.tasks import TASK_NAMES, make_task

    if regions is None and task in TASK_NAMES:
        return _Spec(make_task(task, preset=meta["robot"]["preset"], horizon=horizon).formula, radius, horizon)
    from dscrl.stl import CirclePredicate, parse

    if regions is None:
        regions = {r["name"]: (tuple(r["center"]), r["radius"]) for r in meta["task"]["regions"]}
    predicates = {name: CirclePredicate(tuple(center), float(r)) for name, (center, r) in regions.items()}
    return _Spec(parse(task, predicates=predicates), radius, horizon)


# ----------------------------------------------------------------------------- the runtime
class PolicyRuntime:
    """Plan on a map, then follow the plan one velocity command per control period.

    Args:
        folder: an export folder (``deploy.json`` + the model files), or an :class:`ExportedPair`.
        world: a :class:`DeployedMap`, a ROS map YAML path, or ``(mask [H, W], extent)``.
        task: a task name (``"loop"``), or STL text over the regions (``dscrl.stl.parse`` syntax,
            ``avoid`` bound to the map's SDF); default: the exported run's task.
        regions: ``{name: ((x, y), radius)}`` discs the spec text names (default: the run's regions).
        threads: intra-op threads of the backend.

    Example (what ``examples/ros2_node.py`` does every scan):
        >>> runtime = PolicyRuntime("exported/", "maps/lab.yaml")           # doctest: +SKIP
        >>> runtime.replan((x, y, yaw))                                      # doctest: +SKIP
        >>> linear, angular = runtime.command((x, y, yaw), scan.ranges, scan.angle_min,
        ...                                   scan.angle_increment)          # doctest: +SKIP
    """

    def __init__(self, folder, world, task: str | None = None, regions: dict | None = None, threads: int = 1):
        self.pair = folder if isinstance(folder, ExportedPair) else ExportedPair(folder, threads)
        meta = self.pair.meta
        robot = meta["robot"]
        if "max_linear_velocity" not in robot:
            raise ValueError(f"the runtime drives a differential-drive TurtleBot3; this pair was trained for "
                             f"{robot['preset']!r}")
        self.side = int(meta["planner_map"]["inputs"][0]["shape"][-1])
        self.horizon = int(meta["task"]["horizon"])
        self.max_linear, self.max_angular = float(robot["max_linear_velocity"]), float(robot["max_angular_velocity"])
        self.goal_radius, self.subgoal_budget = float(robot["goal_radius"]), int(robot["subgoal_budget"])
        self.num_beams, self.max_range = int(robot["num_beams"]), float(robot["max_range"])
        self.control_period = float(robot["control_period"])
        self.action_low = np.asarray(meta["controller"]["action_low"], dtype=np.float32)
        self.action_high = np.asarray(meta["controller"]["action_high"], dtype=np.float32)
        self.spec = _make_spec(task, regions, meta)
        self.set_map(world)

    # ------------------------------------------------------------------ map and plan
    def set_map(self, world) -> None:
        """Use a new map (a :class:`DeployedMap`, a ROS YAML path or ``(mask, extent)``); the plan is dropped."""
        if isinstance(world, DeployedMap):
            if world.mask.shape != (self.side, self.side):
                world = DeployedMap.from_occupancy(world.mask, world.extent, self.side)
        elif isinstance(world, (str, Path)):
            world = DeployedMap.from_ros(world, self.side)
        elif isinstance(world, tuple) and len(world) == 2:
            world = DeployedMap.from_occupancy(world[0], world[1], self.side)
        else:
            raise TypeError(f"world must be a DeployedMap, a ROS map YAML path or (mask, extent), got {type(world).__name__}")
        self._world = world
        # the planner's inputs of this map, and its planner_map outputs now rather than at the first replan
        self._planner_map = (world.mask.astype(np.float32), world.sdf, np.asarray(world.extent, dtype=np.float32))
        self.pair.map_tensors(*self._planner_map)
        self.plan_ = None
        self.status = "no plan"

    @property
    def world(self) -> DeployedMap:
        """The map being planned on (:meth:`set_map` changes it)."""
        return self._world

    @world.setter
    def world(self, world) -> None:
        self.set_map(world)

    def replan(self, pose) -> np.ndarray:
        """Plan from the robot's position ``pose[:2]`` (metres, map frame) and start following it at
        ``g_1``; returns the plan ``[T+1, 2]``."""
        x0 = np.asarray(pose, dtype=np.float32)[:2]
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"pose must be finite (x, y[, yaw]) metres, got {pose!r}")
        self.plan_ = self.pair.plan(*self._planner_map, x0)
        self.subgoal_index, self.subgoal_steps, self.steps = 1, 0, 0
        self._commanded = False
        self.executed = np.repeat(self.plan_[:1], self.horizon + 1, axis=0)
        self._plan_robustness = None
        self.status = "following"
        return self.plan_

    @property
    def plan_robustness(self) -> float:
        """phi of the plan being followed (``nan`` without a spec or a plan); computed when first
        read after a :meth:`replan`, so a replan costs the plan only."""
        if self.spec is None or self.plan_ is None:
            return math.nan
        if self._plan_robustness is None:
            self._plan_robustness = self.spec.robustness(self.plan_, self.world)
        return self._plan_robustness

    @property
    def plan(self) -> np.ndarray | None:
        """The plan being followed ``[T+1, 2]`` (None before the first :meth:`replan`)."""
        return self.plan_

    @property
    def subgoal(self) -> np.ndarray:
        """The current subgoal (metres, map frame)."""
        return self.plan_[min(self.subgoal_index, self.horizon)]

    def executed_robustness(self) -> float:
        """phi of the executed trajectory at the plan's clock: the position at which each subgoal
        was reached, the last position for those not reached (``nan`` without a spec)."""
        if self.spec is None or self.plan_ is None:
            return math.nan
        return self.spec.robustness(self.executed, self.world)

    # ------------------------------------------------------------------ control
    def _advance(self, position: np.ndarray) -> None:
        """The plan-following transform's step: a subgoal within the goal radius is reached."""
        self.steps += 1
        self.subgoal_steps += 1
        distance = np.linalg.norm((self.subgoal - position).astype(np.float32))
        if distance <= self.goal_radius:
            self.executed[self.subgoal_index:] = position
            self.subgoal_index += 1
            self.subgoal_steps = 0
        if self.subgoal_index > self.horizon:
            self.status = "finished"
        elif self.subgoal_steps >= self.subgoal_budget:
            self.executed[self.subgoal_index:] = position
            self.status = "stuck"

    def _relative(self, goal: np.ndarray, position: np.ndarray, heading: np.float32) -> np.ndarray:
        delta = (goal - position).astype(np.float32)
        cos, sin = np.cos(heading), np.sin(heading)
        return np.array([cos * delta[0] + sin * delta[1], -sin * delta[0] + cos * delta[1]], dtype=np.float32)

    def controller_inputs(self, pose, ranges, angle_min: float = 0.0, angle_increment: float | None = None) -> dict:
        """What the controller reads at ``pose`` with this scan (the simulator's ``observation``,
        ``goal_obs`` and, where the run used them, ``next_goal_obs`` and ``subgoal_time``)."""
        pose = np.asarray(pose, dtype=np.float32)
        position, heading = pose[:2], pose[2]
        beams = scan_to_beams(ranges, self.num_beams, self.max_range, angle_min, angle_increment)
        observation = np.concatenate([position, [np.sin(heading), np.cos(heading)],
                                      beams * np.float32(1.0 / self.max_range)]).astype(np.float32)
        after = self.plan_[min(self.subgoal_index + 1, self.horizon)]
        return {"observation": observation, "goal_obs": self._relative(self.subgoal, position, heading),
                "next_goal_obs": self._relative(after, position, heading),
                "subgoal_time": np.array([self.subgoal_steps / self.subgoal_budget], dtype=np.float32)}

    def command(self, pose, ranges, angle_min: float = 0.0, angle_increment: float | None = None,
                replan: bool = False) -> tuple[float, float]:
        """The velocity command ``(linear m/s, angular rad/s)`` for the robot at ``pose`` (x, y metres
        and yaw radians in the map frame) with this LiDAR scan; call once per control period.

        Plans first when there is no plan or ``replan`` is set. Zero once the plan is finished or
        a subgoal's budget ran out (:attr:`status` says which; :meth:`replan` starts again)."""
        pose = np.asarray(pose, dtype=np.float32).reshape(-1)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be finite (x, y, yaw), got {pose.tolist()}")
        if replan or self.plan_ is None:
            self.replan(pose)
        elif self._commanded and self.status == "following":
            self._advance(pose[:2])
        if self.status != "following":
            return 0.0, 0.0
        action = self.pair.act(self.controller_inputs(pose, ranges, angle_min, angle_increment))
        self._commanded = True
        self.last_action = np.clip(action, self.action_low, self.action_high)
        return float(self.last_action[0]) * self.max_linear, float(self.last_action[1]) * self.max_angular
