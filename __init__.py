"""dronekt: knowledge transfer between drone RL tasks (Jang & Kim), on a pybullet quadrotor.

The repository is the package: its folders install as `dronekt.pipeline` (the phases),
`dronekt.viz` (Rerun recordings, figures, the report) and `dronekt.schemas` (the dataset's
protobuf schema). Importing `dronekt` registers the gymnasium tasks without loading the
simulator; `DroneEnv` (pybullet) loads on first use.
"""

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from pathlib import Path

import gymnasium as gym

from dronekt.pipeline.config import ENV_IDS, TASKS

__version__ = "0.1.0"

for _task, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="dronekt.pipeline.sim.env:DroneEnv", kwargs={"task": _task})


class _OldNames(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Checkpoints pickle their policy classes by module name: those written before the dronekt.*
    namespace as `pipeline.*`, those written before the sub-packages as `dronekt.pipeline.policies`.
    Those names resolve to the dronekt modules themselves (never to a second copy of the same
    files), unless another installed package owns the name."""

    NAMES = ("pipeline", "viz", "schemas")
    MOVED = {"pipeline.policies": "pipeline.agents.policies"}  # the module an SB3 zip's classes come from
    HOME = Path(__file__).resolve().parent

    def find_spec(self, name, path=None, target=None):
        if name.startswith("dronekt."):
            return importlib.util.spec_from_loader(name, self) if name[8:] in self.MOVED else None
        top = name.partition(".")[0]
        if top not in self.NAMES:
            return None
        if "." in name:  # a submodule: only below a top-level name this finder gave
            ours = getattr(sys.modules.get(top), "__name__", "") == f"dronekt.{top}"
        else:
            found = importlib.machinery.PathFinder.find_spec(name)
            ours = found is None or (found.origin and Path(found.origin).resolve().parent == self.HOME / name)
        return importlib.util.spec_from_loader(name, self) if ours else None

    def create_module(self, spec):
        name = spec.name.removeprefix("dronekt.")
        module = importlib.import_module(f"dronekt.{self.MOVED.get(name, name)}")
        self._own_spec = module.__spec__  # importlib sets the alias spec on it: exec_module puts it back
        return module

    def exec_module(self, module):
        module.__spec__ = self._own_spec


if not any(isinstance(f, _OldNames) for f in sys.meta_path):
    sys.meta_path.insert(0, _OldNames())


# The Python API (dronekt.pipeline.api), the settings it takes and the architecture registry, loaded on
# first use so that `import dronekt` stays light (no torch, no simulator).
_LAZY = {"DroneEnv": "dronekt.pipeline.sim.env", "register_architecture": "dronekt.pipeline.agents.policies",
         **{name: "dronekt.pipeline.aids" for name in ("PretrainAids", "Rounds", "FinetuneAids")},
         **{name: "dronekt.pipeline.api" for name in ("collect", "pretrain", "finetune", "evaluate", "CollectResult",
                                                      "PretrainResult", "FinetuneResult", "EvaluateResult")},
         **{name: "dronekt.pipeline.config" for name in ("CollectConfig", "PretrainConfig", "PPOConfig", "EnvConfig")}}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dronekt' has no attribute {name!r}")


__all__ = ["ENV_IDS", "TASKS", "__version__", *_LAZY]
