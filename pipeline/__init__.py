"""dronekt: knowledge transfer between drone RL tasks (Jang & Kim), on a pybullet quadrotor."""

import gymnasium as gym

from pipeline.env import ENV_IDS, TASKS, DroneEnv

__version__ = "0.1.0"

for _task, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="pipeline.env:DroneEnv", kwargs={"task": _task})

__all__ = ["ENV_IDS", "TASKS", "DroneEnv", "__version__"]
