"""One robot of a batched dscrl env as a gymnasium env with numpy arrays.

:class:`SingleRobotGymEnv` owns what the registered ids ``dscrl/TurtleBot3-v0`` and
``dscrl/Doggo-v0`` share: a one-robot torchrl env underneath, ``reset(options={"goal": (x, y)})``,
the step with a shape-checked action, the recent path for ``render()``, and the observation as a
``Dict`` of ``"observation"``, ``"goal_obs"`` and ``"goal"``. A robot's subclass builds its env and
its spaces, and names any extra ``info`` flags.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict


class SingleRobotGymEnv(gymnasium.Env):
    """Base of the single-robot gymnasium envs; subclasses set ``env``, the spaces and ``info_flags``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    observation_keys = ("observation", "goal_obs", "goal")
    info_flags: tuple[str, ...] = ("goal_reached", "collision")

    def __init__(self, env, render_mode: str | None = None, path_length: int = 100):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = env
        self.render_mode = render_mode
        self.path_length = int(path_length)
        self._td = None
        self._path: list[np.ndarray] = []

    def _obs(self, td) -> dict:
        return {key: td[key][0].cpu().numpy().astype(np.float32) for key in self.observation_keys}

    def _info(self, td) -> dict:
        info = {flag: bool(td[flag][0, 0]) for flag in self.info_flags}
        info["position"] = td["position"][0].cpu().numpy()
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        td_in = None
        if options and "goal" in options:
            goal = torch.as_tensor(np.asarray(options["goal"], dtype=np.float32).reshape(1, 2))
            td_in = TensorDict({"goal": goal}, batch_size=[1])
        self._td = self.env.reset(td_in, set_state=td_in is not None)
        self._path = [self._td["position"][0].cpu().numpy()]
        return self._obs(self._td), self._info(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        td = self._td.exclude("next").set("action", torch.as_tensor(action).reshape(1, -1))
        nxt = self.env.step(td)["next"]
        self._td = nxt
        self._path = (self._path + [nxt["position"][0].cpu().numpy()])[-self.path_length:]
        return (
            self._obs(nxt),
            float(nxt["reward"][0, 0]),
            bool(nxt["terminated"][0, 0]),
            bool(nxt["truncated"][0, 0]),
            self._info(nxt),
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.env.render(0, path=np.asarray(self._path))

    def close(self):
        if not self.env.is_closed:
            self.env.close()
