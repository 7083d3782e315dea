"""Doggo, the paper's high-dimensional robot (section 5), as a batched torchrl env on MuJoCo.

This module owns :class:`DoggoEnv` (a torchrl ``EnvBase`` of ``num_envs`` quadrupeds, each on its
own map of a ``MapPool``) and :class:`DoggoGymEnv` (one robot, numpy, registered as
``dscrl/Doggo-v0``). The model (robot MJCF, walls, obstacle geoms) is built in
:mod:`dscrl.envs.doggo_model`; the goal-conditioned pieces shared with the TurtleBot3 (the control
reward of eq. (10), the goal in the robot frame, the flags, the map bookkeeping, start and goal
sampling) come from :mod:`dscrl.envs.common`.

Physics batching: one compiled ``MjModel`` per map of the pool (built on first use and cached;
every model has the same size signature because the obstacle geoms are padded to a fixed number of
slots), and all robots stepped together by ``mujoco.rollout`` on a persistent thread pool, which
runs outside the Python interpreter lock. A control period is ``frame_skip`` physics steps of
0.01 s (0.1 s by default); the action is held over the period.

The 74-D observation (``docs/doggo.md`` lists every entry), from MuJoCo state and sensors after the
control period:

====== ===== ==========================================================================
index  size  content
====== ===== ==========================================================================
0      12    sin of the 12 joint angles (actuator order: 4 hip azimuths, 4 hip elevations, 4 ankles)
12     12    cos of the same angles
24     12    the 12 joint velocities (rad/s)
36     4     foot touch sensors (N), legs fl, fr, bl, br
40     4     foot contact flags (1.0 where the foot's touch sensor is > 0)
44     3     accelerometer (m/s^2, torso frame)
47     3     velocimeter (m/s, torso frame)
50     3     gyro (rad/s, torso frame)
53     3     magnetometer (torso frame)
56     2     torso position (x, y), world frame, metres
58     16    LiDAR: ranges to walls and obstacles / ``lidar_max_range``, 1.0 when nothing is hit;
             beam k points at heading + 2 pi k / 16 in the horizontal plane through the torso
====== ===== ==========================================================================

Sensor values are MuJoCo's ``sensordata`` of the last physics step of the period, which, as in
``mj_step``, are computed at the start of that step.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import gymnasium
import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dscrl.envs import doggo_model
from dscrl.envs.gym_adapter import BatchedGymVectorEnv, SingleRobotGymEnv
from dscrl.envs.common import (
    FreeSpaceSampler,
    RobotMaps,
    as_input_tensor,
    check_positive,
    check_start_groups,
    control_reward,
    episode_flags,
    goal_conditioned_observation_spec,
    goal_in_robot_frame,
    goal_state_spec,
    draw_reset_rows,
    require_finite,
)

__all__ = ["DoggoEnv", "DoggoGymEnv", "DoggoVectorEnv", "doggo_spaces", "OBSERVATION_DIM", "ACTION_DIM", "OBSERVATION_BLOCKS"]

ACTION_DIM = 12
LIDAR_BEAMS = 16
#: Radius of the disc the robot's feet stay in when standing (metres), the ``doggo`` map preset's robot radius.
ROBOT_RADIUS = 0.2
#: Name -> slice of each block of the 74-D observation.
OBSERVATION_BLOCKS = {
    "joint_sin": slice(0, 12),
    "joint_cos": slice(12, 24),
    "joint_velocity": slice(24, 36),
    "foot_touch": slice(36, 40),
    "foot_contact": slice(40, 44),
    "accelerometer": slice(44, 47),
    "velocimeter": slice(47, 50),
    "gyro": slice(50, 53),
    "magnetometer": slice(53, 56),
    "position": slice(56, 58),
    "lidar": slice(58, 74),
}
OBSERVATION_DIM = 74

_FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_QPOS_OFFSET = 1  # the full-physics state starts with the time, then qpos, then qvel


def _quaternion_yaw(quat: np.ndarray) -> np.ndarray:
    """Heading (rad) of the torso's x axis projected on the floor, from ``[..., 4]`` (w, x, y, z)."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _default_pool(num_maps: int, resolution: int, seed: int):
    from dscrl.maps import LayoutGenerator, MapPool

    return MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=num_maps, resolution=resolution, seed=seed)


class DoggoEnv(EnvBase):
    """A batch of ``num_envs`` Doggo quadrupeds in MuJoCo, each on a map of ``map_pool``, goal-conditioned.

    Keys (``docs/architecture.md``): ``"observation" [N, 74]``, ``"goal"`` (world frame, a state: set
    it in the reset or step input to change it), ``"goal_obs"`` (robot frame), ``"position"``,
    ``("map", "mask" | "sdf" | "extent")``, ``"map_index"``, ``"reward"`` (eq. 10, plus
    ``upright_weight`` times the torso's up-axis z component), ``"goal_reached"``, ``"collision"``
    with its reason in ``"obstacle_contact"`` (a robot geom other than a foot touches a wall or an
    obstacle) and ``"fell"`` (torso below ``fall_height``), ``"done"``, ``"terminated"``, ``"truncated"``.

    Args:
        num_envs: number of robots.
        map_pool: a ``dscrl.maps.MapPool``; default ``MapPool.generate`` of ``num_maps`` maps of the
            ``"doggo"`` preset (3 x 3 m, 15 obstacles). Obstacle geoms come from ``map_pool.layouts``
            when the pool keeps them, else are traced from its masks.
        num_maps, map_resolution: size of the default pool.
        goal_radius: goal reached within this distance of the torso (metres).
        max_episode_steps: truncation after this many control steps (``None``: never).
        terminate_on_goal: ``goal_reached`` terminates the episode (a collision always does).
        fall_height: the robot has fallen when its torso centre is below this height (metres).
        upright_weight: weight of the optional upright term added to eq. (10) (0: eq. 10 alone).
        lidar_max_range: LiDAR range (metres) that normalises the beams to [0, 1].
        frame_skip: physics steps of 0.01 s per control step.
        num_threads: threads of the ``mujoco.rollout`` pool (default: ``min(2, cpu_count)``).
        include_map: write the ``("map", ...)`` entries (the ``map_index`` is always written).
        clearance: minimal distance of starts and goals to any obstacle (default: the preset's
            robot radius, 0.2 m, plus 0.05 m).
        min_goal_distance: goals closer than this to the start are redrawn (metres).
        start_groups: at a reset of every robot, robots ``k*g .. k*g+g-1`` share one map, start,
            heading and goal (default 1: each draws its own); see :class:`~dscrl.envs.TurtleBotEnv`.
        seed: seed of the env's generator (starts, goals, headings, maps) and of the default pool;
            ``None`` draws one.

    Example:
        >>> env = DoggoEnv(num_envs=4, num_maps=2, map_resolution=64, seed=0)
        >>> td = env.rollout(3)
        >>> td["observation"].shape, td["next", "reward"].shape
        (torch.Size([4, 3, 74]), torch.Size([4, 3, 1]))
    """

    batch_locked = True
    # The control period is ``frame_skip`` physics steps inside one ``mujoco.rollout`` call, so
    # torchrl must not wrap the env in its own FrameSkipTransform.
    _has_frame_skip = True
    # ``reset(td, set_state=True)`` uses a ``"goal"`` in ``td`` for every reset robot (torchrl's switch
    # for a reset to a given state); a plain ``reset(td)`` uses it for the robots whose goal it changes.
    _supports_set_state = True

    def __init__(
        self,
        num_envs: int = 1,
        map_pool=None,
        *,
        num_maps: int = 16,
        map_resolution: int = 224,
        goal_radius: float = 0.2,
        max_episode_steps: Optional[int] = 500,
        terminate_on_goal: bool = True,
        fall_height: float = 0.1,
        upright_weight: float = 0.0,
        lidar_max_range: float = 3.0,
        frame_skip: int = 10,
        num_threads: Optional[int] = None,
        include_map: bool = True,
        clearance: Optional[float] = None,
        min_goal_distance: float = 0.5,
        seed: Optional[int] = 0,
        device="cpu",
        start_groups: int = 1,
    ):
        if int(num_envs) != num_envs or int(num_envs) < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.start_groups = check_start_groups(start_groups, int(num_envs))
        if int(frame_skip) != frame_skip or int(frame_skip) < 1:
            raise ValueError(f"frame_skip must be a positive integer, got {frame_skip!r}")
        if max_episode_steps is not None and (int(max_episode_steps) != max_episode_steps or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
        num_envs = int(num_envs)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.goal_radius = check_positive("goal_radius", goal_radius)
        self.fall_height = check_positive("fall_height", fall_height)
        self.upright_weight = check_positive("upright_weight", upright_weight, allow_zero=True)
        self.lidar_max_range = check_positive("lidar_max_range", lidar_max_range)
        self.min_goal_distance = check_positive("min_goal_distance", min_goal_distance, allow_zero=True)
        self.clearance = 0.25 if clearance is None else check_positive("clearance", clearance, allow_zero=True)
        self.frame_skip = int(frame_skip)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.terminate_on_goal = bool(terminate_on_goal)
        self.include_map = bool(include_map)

        if map_pool is None:
            map_pool = _default_pool(int(num_maps), int(map_resolution), 0 if seed is None else int(seed))
        self.map_pool = map_pool
        self.maps = RobotMaps(map_pool, num_envs, self.device, include_map=self.include_map)
        self._free_space = FreeSpaceSampler(self.maps.sdf, self.maps.extent, self.clearance)

        # Obstacle primitives of every map, so that all models get the same body and geom counts.
        self._primitives = [doggo_model.obstacle_primitives(map_pool, k) for k in range(self.maps.num_maps)]
        self.num_obstacle_bodies = max(1, max(len(groups) for groups in self._primitives))
        self.num_obstacle_geoms = max(doggo_model.geom_slots(groups, self.num_obstacle_bodies) for groups in self._primitives)
        threads = min(2, os.cpu_count() or 1) if num_threads is None else int(num_threads)
        if threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {num_threads!r}")
        self.num_threads = threads
        self._ray_threads = 2 if threads > 1 else 1  # see _lidar: rays are cast on at most two threads
        self._models: dict[int, tuple[mujoco.MjModel, tuple[mujoco.MjData, ...]]] = {}
        model, _ = self._map_model(0)
        self._standing_qpos = doggo_model.standing_pose(doggo_model.load_robot_spec().compile())
        self._index_model(model)

        self._rollout = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._thread_data = [mujoco.MjData(model) for _ in range(threads)]

        n = num_envs
        self._robot_models: list[mujoco.MjModel] = [model] * n
        self._state = np.zeros((n, self._nstate))
        self._control = np.zeros((n, self.frame_skip, model.nu))
        self._state_out = np.zeros((n, self.frame_skip, self._nstate))
        self._sensor_out = np.zeros((n, self.frame_skip, model.nsensordata))
        self._last_sensors = np.zeros((n, model.nsensordata))
        self._observation = np.zeros((n, OBSERVATION_DIM))
        self._obstacle_contact = np.zeros(n, dtype=bool)
        self._fell = np.zeros(n, dtype=bool)
        # NaN until the first reset, so that any goal given to that reset counts as a change.
        self._goal = torch.full((n, 2), float("nan"), dtype=torch.float32, device=self.device)
        self._position = torch.zeros(n, 2, dtype=torch.float32, device=self.device)
        self._heading = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._step_count = torch.zeros(n, dtype=torch.int64, device=self.device)
        self._robot_ray_data: list[tuple[mujoco.MjData, ...]] = [self._models[0][1]] * n
        self._ray_pool = ThreadPoolExecutor(max_workers=1) if threads > 1 else None
        self._ray_group = np.zeros(6, dtype=np.uint8)
        self._ray_group[doggo_model.OBSTACLE_GROUP] = 1
        self._beam_angles = 2.0 * math.pi * np.arange(LIDAR_BEAMS) / LIDAR_BEAMS

        self._make_specs()
        self._generator = torch.Generator()
        self._set_seed(seed)

    # ------------------------------------------------------------------ model bookkeeping
    def _map_model(self, index: int) -> tuple[mujoco.MjModel, tuple[mujoco.MjData, ...]]:
        """The compiled model of map ``index`` and a data whose static geom poses are computed for
        each ray-casting thread (see :meth:`_lidar`)."""
        entry = self._models.get(index)
        if entry is None:
            extent = np.asarray(self.maps.extent[index].cpu(), dtype=np.float64)
            model = doggo_model.build_model(extent, self._primitives[index], self.num_obstacle_bodies, self.num_obstacle_geoms)
            datas = tuple(mujoco.MjData(model) for _ in range(self._ray_threads))
            for data in datas:
                mujoco.mj_kinematics(model, data)
            entry = (model, datas)
            self._models[index] = entry
        return entry

    def _index_model(self, model: mujoco.MjModel) -> None:
        self._nstate = mujoco.mj_stateSize(model, _FULL_STATE)
        joint_ids = [model.joint(name).id for name in doggo_model.JOINT_NAMES]
        self._joint_qpos = np.array([model.jnt_qposadr[j] for j in joint_ids])
        self._joint_qvel = np.array([model.jnt_dofadr[j] for j in joint_ids])
        adr = {model.sensor(i).name: (model.sensor_adr[i], model.sensor_dim[i]) for i in range(model.nsensor)}

        def block(name):
            start, dim = adr[name]
            return slice(int(start), int(start + dim))

        self._touch_adr = np.array([adr[f"touch_{leg}"][0] for leg in doggo_model.LEGS])
        self._imu_blocks = [block(name) for name in ("accelerometer", "velocimeter", "gyro", "magnetometer")]
        self._contact_all = int(adr["contact_robot_obstacles"][0])
        self._contact_feet = np.array([adr[f"contact_foot_{leg}_obstacles"][0] for leg in doggo_model.LEGS])
        self._torso_body = model.body("torso").id
        self.model_facts = {
            "timestep": float(model.opt.timestep),
            "control_period": float(model.opt.timestep) * self.frame_skip,
            "robot_mass": float(model.body_subtreemass[model.body("torso").id]),
            "standing_height": float(self._standing_qpos[2]),
            "nq": int(model.nq),
            "nv": int(model.nv),
            "nu": int(model.nu),
        }

    def _make_specs(self) -> None:
        n = self.num_envs
        observation = goal_conditioned_observation_spec(
            n, self.maps.map_shape, self.maps.num_maps, device=self.device, include_map=self.include_map
        )
        observation["observation"] = Unbounded(shape=(n, OBSERVATION_DIM), dtype=torch.float32, device=self.device)
        observation["obstacle_contact"] = Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
        observation["fell"] = Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
        self.observation_spec = observation
        self.state_spec = goal_state_spec(n, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, ACTION_DIM), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            shape=(n,),
            device=self.device,
        )

    def _set_seed(self, seed: Optional[int]):
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._generator.manual_seed(int(seed))
        return seed

    @property
    def control_period(self) -> float:
        """Seconds per env step: ``frame_skip`` physics steps of the model's timestep (10 x 0.01 s = 0.1 s
        by default), as :attr:`TurtleBotEnv.control_period <dscrl.envs.TurtleBotEnv>` (read by the
        recipe and ``dscrl eval`` to turn steps into the paper's time-to-reach)."""
        return self.model_facts["control_period"]

    # ------------------------------------------------------------------ observation
    def _observe(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, sensors: np.ndarray) -> np.ndarray:
        """The 74-D observation of robots ``rows`` from their ``qpos``, ``qvel`` and ``sensordata``."""
        count = len(rows)
        obs = np.empty((count, OBSERVATION_DIM))
        angles = qpos[:, self._joint_qpos]
        obs[:, 0:12] = np.sin(angles)
        obs[:, 12:24] = np.cos(angles)
        obs[:, 24:36] = qvel[:, self._joint_qvel]
        touch = sensors[:, self._touch_adr]
        obs[:, 36:40] = touch
        obs[:, 40:44] = touch > 0.0
        for k, block in enumerate(self._imu_blocks):
            obs[:, 44 + 3 * k : 47 + 3 * k] = sensors[:, block]
        obs[:, 56:58] = qpos[:, 0:2]
        obs[:, 58:74] = self._lidar(rows, qpos)
        return obs

    def _lidar(self, rows: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """16 horizontal rays from the torso centre against walls and obstacles (geom group 3)."""
        count = len(rows)
        out = np.empty((count, LIDAR_BEAMS))
        angles = _quaternion_yaw(qpos[:, 3:7])[:, None] + self._beam_angles
        dirs = np.zeros((count, LIDAR_BEAMS, 3))
        dirs[..., 0] = np.cos(angles)
        dirs[..., 1] = np.sin(angles)
        origins = np.ascontiguousarray(qpos[:, 0:3])

        def cast(start: int, stop: int, thread: int) -> None:
            # Each thread casts on its own MjData of the map: mj_multiRay works in the data's stack,
            # so two threads on one data crash (seen with mujoco 4.2).
            geomid = np.empty(LIDAR_BEAMS, dtype=np.int32)
            for k in range(start, stop):
                row = rows[k]
                mujoco.mj_multiRay(
                    self._robot_models[row], self._robot_ray_data[row][thread], origins[k], dirs[k].reshape(-1),
                    self._ray_group, 1, -1, geomid, out[k], None, LIDAR_BEAMS, self.lidar_max_range,
                )

        if self._ray_pool is not None and count >= 8:
            # mj_multiRay releases the interpreter lock: cast half of the robots on a second thread.
            half = count // 2
            pending = self._ray_pool.submit(cast, half, count, 1)
            cast(0, half, 0)
            pending.result()
        else:
            cast(0, count, 0)
        return np.where(out >= 0.0, np.minimum(out, self.lidar_max_range) / self.lidar_max_range, 1.0)

    def relative_goal(self, goal: torch.Tensor) -> torch.Tensor:
        """World-frame ``goal [N, 2]`` relative to each robot's current pose, in the robot frame (metres)."""
        goal = as_input_tensor(goal, "goal", (self.num_envs, 2), torch.float32, self.device, "world coordinates")
        return goal_in_robot_frame(goal, self._position, self._heading)

    def _write_pose(self, rows: Optional[torch.Tensor], qpos: np.ndarray) -> None:
        """Store position and heading of robots ``rows`` (``None``: all, in order) from their ``qpos``."""
        pose = np.concatenate([qpos[:, 0:2], _quaternion_yaw(qpos[:, 3:7])[:, None]], axis=1)
        pose = torch.from_numpy(pose).to(self.device, torch.float32)
        if rows is None:
            self._position.copy_(pose[:, 0:2])
            self._heading.copy_(pose[:, 2])
        else:
            self._position[rows] = pose[:, 0:2]
            self._heading[rows] = pose[:, 2]

    def _output(self, observation: np.ndarray, obstacle_contact, fell) -> TensorDict:
        out = TensorDict(
            {
                "observation": torch.as_tensor(observation, dtype=torch.float32, device=self.device),
                "goal": self._goal.clone(),
                "goal_obs": goal_in_robot_frame(self._goal, self._position, self._heading),
                "position": self._position.clone(),
                "obstacle_contact": torch.as_tensor(obstacle_contact, device=self.device).reshape(-1, 1),
                "fell": torch.as_tensor(fell, device=self.device).reshape(-1, 1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        self.maps.write(out)
        return out

    # ------------------------------------------------------------------ reset and step
    def _reset(self, tensordict: Optional[TensorDictBase] = None, set_state: bool = False, **kwargs) -> TensorDictBase:
        n = self.num_envs
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            rows = torch.arange(n, device=self.device)
        else:
            rows = reset.reshape(n).nonzero(as_tuple=True)[0].to(self.device)
        if rows.numel():
            self._reset_rows(rows, tensordict, set_state)
        out = self._output(self._observation, self._obstacle_contact, self._fell)
        distance = torch.linalg.vector_norm(self._goal - self._position, dim=-1, keepdim=True)
        out.set("goal_reached", distance <= self.goal_radius)
        out.set("collision", out["obstacle_contact"] | out["fell"])
        return out

    @property
    def _nq(self) -> int:
        return self._robot_models[0].nq

    @property
    def _nv(self) -> int:
        return self._robot_models[0].nv

    def _observe_all(self) -> np.ndarray:
        qpos = self._state[:, _QPOS_OFFSET : _QPOS_OFFSET + self._nq]
        qvel = self._state[:, _QPOS_OFFSET + self._nq : _QPOS_OFFSET + self._nq + self._nv]
        return self._observe(np.arange(self.num_envs), qpos, qvel, self._last_sensors)

    def _reset_rows(self, rows: torch.Tensor, given: Optional[TensorDictBase], set_state: bool = False) -> None:
        """New map, start, heading and goal for ``rows``.

        A ``"goal"`` in the reset input is used for every reset robot with ``set_state``, else for the
        robots whose goal it changes; a robot whose input goal equals its current one (torchrl carries
        the last goal into a partial reset) gets a freshly sampled goal on its new map.
        """
        count = rows.numel()
        given_goal = None if given is None else given.get("goal", None)
        if given_goal is not None:
            # Checked before any draw: a bad goal leaves the robots, maps and generator as they were.
            given_goal = as_input_tensor(given_goal, "goal", (self.num_envs, 2), torch.float32, self.device,
                                         "world coordinates")[rows]
            require_finite(goal=given_goal)
        group = self.start_groups if count == self.num_envs else 1
        map_index, start, goal, heading = draw_reset_rows(self.maps, self._free_space, rows, group, self._generator,
                                                          self.min_goal_distance, heading_dtype=torch.float64)
        goal = goal.to(self.device, torch.float32)
        if given_goal is not None:
            if set_state:
                goal = given_goal
            else:
                changed = (given_goal != self._goal[rows]).any(-1, keepdim=True)
                goal = torch.where(changed, given_goal, goal)
        self._goal[rows] = goal.to(self.device, torch.float32)
        self._step_count[rows] = 0
        for k in range(count):
            model, ray_data = self._map_model(int(map_index[k]))
            self._robot_models[int(rows[k])] = model
            self._robot_ray_data[int(rows[k])] = ray_data
        self._stand(rows, start.double().cpu().numpy(), heading.cpu().numpy())

    def _stand(self, rows: torch.Tensor, position: np.ndarray, heading: np.ndarray) -> None:
        """Put robots ``rows`` at rest in the standing pose at ``position [n, 2]``, turned to ``heading [n]``."""
        scratch = self._thread_data[0]
        for k in range(rows.numel()):
            row = int(rows[k])
            model = self._robot_models[row]
            mujoco.mj_resetData(model, scratch)
            qpos = self._standing_qpos.copy()
            qpos[0:2] = position[k]
            yaw = float(heading[k])
            qpos[3:7] = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
            scratch.qpos[:] = qpos
            mujoco.mj_forward(model, scratch)
            mujoco.mj_getState(model, scratch, self._state[row], _FULL_STATE)
            self._last_sensors[row] = scratch.sensordata
        index = rows.cpu().numpy()
        qpos = self._state[index, _QPOS_OFFSET : _QPOS_OFFSET + self._nq]
        qvel = self._state[index, _QPOS_OFFSET + self._nq : _QPOS_OFFSET + self._nq + self._nv]
        self._write_pose(rows, qpos)
        self._observation[index] = self._observe(index, qpos, qvel, self._last_sensors[index])
        self._obstacle_contact[index] = False
        self._fell[index] = False

    def place(self, env_ids, position, heading=None) -> TensorDict:
        """Move robots ``env_ids [n]`` to ``position [n, 2]`` (world, metres) in the standing pose at
        rest, turned to ``heading [n]`` (rad, default 0); map, goal and step count are kept.

        Returns the env's current output (as a reset would), e.g. to evaluate from chosen starts.
        """
        try:
            env_ids = torch.as_tensor(env_ids).reshape(-1)
            position = np.asarray(torch.as_tensor(position, dtype=torch.float64).cpu(), dtype=np.float64).reshape(-1, 2)
            heading = np.zeros(len(env_ids)) if heading is None else np.asarray(heading, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"place needs integer env_ids [n], position [n, 2] and heading [n] numbers: {exc}") from None
        if env_ids.is_floating_point() or env_ids.dtype == torch.bool or env_ids.is_complex():
            raise TypeError(f"env_ids must be integers, got dtype {env_ids.dtype}")
        env_ids = env_ids.to(torch.int64)
        if not (np.isfinite(position).all() and np.isfinite(heading).all()):
            raise ValueError(f"place: position and heading must be finite, got position {position.tolist()[:4]}, "
                             f"heading {heading.tolist()[:4]}")
        if len(position) != len(env_ids) or len(heading) != len(env_ids):
            raise ValueError(
                f"place needs one position [2] and heading per robot: got {len(env_ids)} env_ids, "
                f"{len(position)} positions, {len(heading)} headings"
            )
        if len(env_ids) and (int(env_ids.min()) < 0 or int(env_ids.max()) >= self.num_envs):
            raise ValueError(f"env_ids must be in [0, {self.num_envs}), got {env_ids.tolist()}")
        self._stand(env_ids.to(self.device), position, heading)
        return self._reset(TensorDict({"_reset": torch.zeros(self.num_envs, 1, dtype=torch.bool)}, batch_size=self.batch_size))

    def _contact_and_fall(self, sensors: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per robot, over the physics steps of a period (``[N, steps, ...]``): did a non-foot robot
        geom touch a wall or an obstacle, and did the torso drop below ``fall_height``."""
        non_foot = sensors[:, :, self._contact_all] - sensors[:, :, self._contact_feet].sum(-1)
        contact = (non_foot > 0.5).any(axis=1)
        fell = (states[:, :, _QPOS_OFFSET + 2] < self.fall_height).any(axis=1)
        return contact, fell

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Every input is checked before any state changes (the subgoal included): shape and dtype
        # (real numbers are cast to float32, the spec's dtype), then one isfinite reduction over both.
        action = as_input_tensor(tensordict.get("action"), "action", (self.num_envs, ACTION_DIM), torch.float32,
                                 self.device, "joint position commands in [-1, 1]")
        goal = tensordict.get("goal", None)
        if goal is None:
            require_finite(action=action)
        else:
            goal = as_input_tensor(goal, "goal", (self.num_envs, 2), torch.float32, self.device, "world coordinates")
            require_finite(action=action, goal=goal)
            self._goal.copy_(goal)
        control = action.detach().to("cpu", torch.float64).clamp(-1.0, 1.0).numpy()
        self._control[:] = control[:, None, :]
        position_before = self._position.clone()
        self._rollout.rollout(
            self._robot_models, self._thread_data, self._state, self._control,
            nstep=self.frame_skip, state=self._state_out, sensordata=self._sensor_out, skip_checks=True,
        )
        self._state[:] = self._state_out[:, -1]
        self._last_sensors[:] = self._sensor_out[:, -1]
        qpos = self._state[:, _QPOS_OFFSET : _QPOS_OFFSET + self._nq]
        self._write_pose(None, qpos)
        self._step_count += 1
        observation = self._observe_all()
        contact, fell = self._contact_and_fall(self._sensor_out, self._state_out)
        # In place: attribute assignment on an EnvBase goes through nn.Module.__setattr__ (slow).
        self._observation[:] = observation
        self._obstacle_contact[:] = contact
        self._fell[:] = fell
        reward = control_reward(self._goal, position_before, self._position)
        if self.upright_weight:
            up_z = 1.0 - 2.0 * (qpos[:, 4] ** 2 + qpos[:, 5] ** 2)  # torso z axis, world z component
            reward = reward + self.upright_weight * torch.as_tensor(up_z, dtype=torch.float32, device=self.device).reshape(-1, 1)
        collision = torch.as_tensor(contact | fell, device=self.device)
        distance = torch.linalg.vector_norm(self._goal - self._position, dim=-1)
        flags = episode_flags(distance, self.goal_radius, collision, self._step_count, self.max_episode_steps, self.terminate_on_goal)
        out = self._output(observation, contact, fell)
        out.set("reward", reward)
        for key, value in flags.items():
            out.set(key, value)
        return out

    # ------------------------------------------------------------------ rendering
    def render_frame(self, index: int = 0, width: int = 480, height: int = 360, camera: str = "track") -> np.ndarray:
        """RGB frame ``uint8 [height, width, 3]`` of robot ``index`` from MuJoCo's offscreen renderer.

        Needs a GL backend (``MUJOCO_GL=egl`` or ``osmesa``); raises ``RuntimeError`` naming the
        problem when none is available. :meth:`render` (top-down) works everywhere.
        """
        if not 0 <= int(index) < self.num_envs:
            raise ValueError(f"index must be in [0, {self.num_envs}), got {index}")
        model = self._robot_models[index]
        data = mujoco.MjData(model)
        mujoco.mj_setState(model, data, self._state[index], _FULL_STATE)
        mujoco.mj_forward(model, data)
        renderer = self._frame_renderer(model, int(height), int(width))
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()

    def _frame_renderer(self, model, height: int, width: int):
        # One GL context for a whole clip: making one per frame costs more than the frame.
        key = (id(model), height, width)
        kept = getattr(self, "_renderer", None)
        if kept is not None and kept[0] == key:
            return kept[1]
        self._close_renderer()
        try:
            renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # no GL context on this machine
            raise RuntimeError(
                f"MuJoCo's offscreen renderer is unavailable ({exc}); set MUJOCO_GL=egl or MUJOCO_GL=osmesa "
                "with that library installed, or use render() for the top-down view"
            ) from exc
        self._renderer = (key, renderer, model)  # the model is kept alive while its renderer is
        return renderer

    def _close_renderer(self) -> None:
        kept = getattr(self, "_renderer", None)
        if kept is not None:
            kept[1].close()
            self._renderer = None

    @property
    def lidar_block(self) -> tuple[slice, float]:
        """Where the LiDAR ranges sit in ``"observation"`` and the range that normalises them (metres)."""
        return OBSERVATION_BLOCKS["lidar"], self.lidar_max_range

    def lidar_ranges(self) -> torch.Tensor:
        """``[N, 16]`` LiDAR ranges in metres (the observation's last block times ``lidar_max_range``)."""
        lidar = self._observation[:, OBSERVATION_BLOCKS["lidar"]] * self.lidar_max_range
        return torch.as_tensor(lidar, dtype=torch.float32, device=self.device)

    def render(self, index: int = 0, path=None, size: int = 448) -> np.ndarray:
        """Top-down RGB ``uint8 [size, size, 3]`` of robot ``index``: map, pose, LiDAR, goal and ``path [L, 2]``.

        Works everywhere (OpenCV drawing, :func:`dscrl.envs.render.render_top_down`); for a 3-D view
        see :meth:`render_frame`.
        """
        from dscrl.envs.render import render_top_down

        if not 0 <= int(index) < self.num_envs:
            raise ValueError(f"index must be in [0, {self.num_envs}), got {index}")
        m = int(self.maps.map_index[index])
        heading = float(self._heading[index])
        return render_top_down(
            self.maps.mask[m].cpu().numpy(), self.maps.extent[m].cpu().numpy(),
            position=self._position[index].cpu().numpy(), heading=heading, radius=ROBOT_RADIUS,
            goal=self._goal[index].cpu().numpy(), goal_radius=self.goal_radius,
            ray_angles=heading + self._beam_angles, ray_ranges=self.lidar_ranges()[index].cpu().numpy(),
            path=path, size=size,
        )

    def close(self, *, raise_if_closed: bool = True):
        rollout = getattr(self, "_rollout", None)
        if rollout is not None:
            rollout.close()
            self._rollout = None
        ray_pool = getattr(self, "_ray_pool", None)
        if ray_pool is not None:
            ray_pool.shutdown()
            self._ray_pool = None
        self._close_renderer()
        return super().close(raise_if_closed=raise_if_closed)


class DoggoGymEnv(SingleRobotGymEnv):
    """One Doggo as a gymnasium env with numpy arrays (``gymnasium.make("dscrl/Doggo-v0")``).

    Observation: a ``Dict`` with ``"observation"`` (the 74-D vector of :class:`DoggoEnv`),
    ``"goal_obs"`` (goal in the robot frame, metres) and ``"goal"`` (world frame). Action:
    ``Box(-1, 1, (12,))``, the 12 joint position commands. ``info`` carries ``goal_reached``,
    ``collision``, ``obstacle_contact``, ``fell`` and ``position``. ``reset(options={"goal": (x, y)})``
    sets the goal. Keyword arguments go to :class:`DoggoEnv` (``num_envs`` is 1, ``include_map`` is
    off, ``max_episode_steps`` is ``None``: the registered id's ``TimeLimit`` of 500 steps truncates).
    The observation space has finite bounds where they are known (:func:`doggo_spaces`). ``render()`` returns the top-down RGB array (``render_mode="rgb_array"``).

    Example:
        >>> import gymnasium, dscrl.envs
        >>> env = gymnasium.make("dscrl/Doggo-v0", num_maps=2, map_resolution=64)
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape
        (74,)
    """

    info_flags = ("goal_reached", "collision", "obstacle_contact", "fell")

    def __init__(self, render_mode: Optional[str] = None, path_length: int = 100, **kwargs):
        kwargs["num_envs"] = 1
        kwargs["include_map"] = False
        kwargs.setdefault("num_threads", 1)
        # Truncation is gymnasium's TimeLimit (the id sets max_episode_steps=500); pass
        # max_episode_steps= when building this class directly to truncate inside the env.
        kwargs.setdefault("max_episode_steps", None)
        super().__init__(DoggoEnv(**kwargs), render_mode, path_length)
        self.observation_space, self.action_space = doggo_spaces(self.env)

    def _obs(self, td) -> dict:
        obs = super()._obs(td)
        space = self.observation_space["observation"]
        obs["observation"] = np.clip(obs["observation"], space.low, space.high)  # rounding at the bounds
        return obs


class DoggoVectorEnv(BatchedGymVectorEnv):
    """``num_envs`` Doggos as one ``gymnasium.vector.VectorEnv``, stepped together by one
    :class:`DoggoEnv` (``mujoco.rollout``; the vector entry point of ``dscrl/Doggo-v0``)."""

    info_flags = ("goal_reached", "collision", "obstacle_contact", "fell")

    def __init__(self, num_envs: int = 1, render_mode: Optional[str] = None, **kwargs):
        kwargs["include_map"] = False
        env = DoggoEnv(num_envs=num_envs, **kwargs)
        super().__init__(env, *doggo_spaces(env), render_mode=render_mode)


def doggo_spaces(env: DoggoEnv) -> tuple[gymnasium.spaces.Dict, gymnasium.spaces.Box]:
    """The single-robot observation and action spaces of ``env`` (``dscrl/Doggo-v0``'s).

    Finite bounds where they are known (see the table of the module docstring): sin and cos in
    [-1, 1], foot touch >= 0, contact flags and LiDAR in [0, 1], each magnetometer component within
    the model's field strength, the position and goals within a few arena sizes (walls keep the
    robot in); joint velocities, accelerometer, velocimeter and gyro are unbounded.
    """
    low = np.full(OBSERVATION_DIM, -np.inf)
    high = np.full(OBSERVATION_DIM, np.inf)
    blocks = OBSERVATION_BLOCKS
    for name in ("joint_sin", "joint_cos"):
        low[blocks[name]], high[blocks[name]] = -1.0, 1.0
    low[blocks["foot_touch"]] = 0.0
    for name in ("foot_contact", "lidar"):
        low[blocks[name]], high[blocks[name]] = 0.0, 1.0
    field = float(np.linalg.norm(env._robot_models[0].opt.magnetic))
    low[blocks["magnetometer"]], high[blocks["magnetometer"]] = -field, field
    reach = 4.0 * float(env.maps.extent.abs().max())
    low[blocks["position"]], high[blocks["position"]] = -reach, reach
    box = lambda bound: gymnasium.spaces.Box(-bound, bound, shape=(2,), dtype=np.float32)  # noqa: E731
    observation_space = gymnasium.spaces.Dict({
        "observation": gymnasium.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32),
        "goal_obs": box(2 * reach),
        "goal": box(reach),
    })
    return observation_space, gymnasium.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
