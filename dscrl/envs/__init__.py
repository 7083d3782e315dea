"""dscrl.envs: the TurtleBot3 (batched pure torch) and Doggo (MuJoCo) environments.

Both are torchrl ``EnvBase`` subclasses with the keys listed in ``docs/architecture.md``, and both
are registered with gymnasium as single-robot numpy environments:
``gymnasium.make("dscrl/TurtleBot3-v0")`` and ``gymnasium.make("dscrl/Doggo-v0")``.
"""

import gymnasium

_GYM_IDS = {
    "dscrl/TurtleBot3-v0": "dscrl.envs.turtlebot:TurtleBotGymEnv",
    "dscrl/Doggo-v0": "dscrl.envs.doggo:DoggoGymEnv",
}

for _env_id, _entry_point in _GYM_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point=_entry_point)


def __getattr__(name):
    # Lazy imports: importing dscrl.envs for the registry must not load MuJoCo.
    if name in ("TurtleBotEnv", "TurtleBotGymEnv"):
        from dscrl.envs import turtlebot

        return getattr(turtlebot, name)
    if name in ("DoggoEnv", "DoggoGymEnv"):
        from dscrl.envs import doggo

        return getattr(doggo, name)
    raise AttributeError(f"module 'dscrl.envs' has no attribute {name!r}")


__all__ = ["TurtleBotEnv", "TurtleBotGymEnv", "DoggoEnv", "DoggoGymEnv"]
