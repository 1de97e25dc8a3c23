"""dronekt: knowledge transfer between drone RL tasks (Jang & Kim), on a pybullet quadrotor.

Importing the package registers the gymnasium tasks without loading the simulator; `DroneEnv`
(pybullet) loads on first use, so `import pipeline.config` stays light.
"""

import gymnasium as gym

from pipeline.config import ENV_IDS, TASKS

__version__ = "0.1.0"

for _task, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="pipeline.env:DroneEnv", kwargs={"task": _task})


def __getattr__(name: str):
    if name == "DroneEnv":
        from pipeline.env import DroneEnv

        return DroneEnv
    raise AttributeError(f"module 'pipeline' has no attribute {name!r}")


__all__ = ["ENV_IDS", "TASKS", "DroneEnv", "__version__"]
