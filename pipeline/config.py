"""Typed configuration of the world, resolved once and written next to every output."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Literal

from dronekt.pipeline.aids import PretrainAids, Rounds
from dronekt.pipeline.checks import check_count, check_fraction, check_number, check_rate, with_changes
from dronekt.pipeline.errors import ConfigError

# The paper's tasks and the view each observes: target navigation (the source) and target search
# with three cameras; SENSORS names a target task by its camera.
TASKS = {"navigation": "nav", "search-depth": "depth", "search-rgbd": "rgbd", "search-rgb": "rgb"}
SENSORS = {"depth": "search-depth", "rgbd": "search-rgbd", "rgb": "search-rgb"}
ENV_IDS = {
    "navigation": "dronekt/TargetNavigation-v0",
    "search-depth": "dronekt/TargetSearch-Depth-v0",
    "search-rgbd": "dronekt/TargetSearch-RGBD-v0",
    "search-rgb": "dronekt/TargetSearch-RGB-v0",
}


# Processes that fly episodes (Phase 1, a relabel round): one per core. The bytes of a dataset do
# not depend on it (every episode has its own world seed).
WORKERS = os.cpu_count() or 1


MAX_FRAME_STACK = 16  # the most frames an observation stacks (84 x 84 x 4 x 16 bytes a sample)


@dataclass(frozen=True)
class EnvConfig:
    """Difficulty and physics of one world. Every length is in metres, every angle in degrees."""

    room_size: float = 6.0  # side of the square room
    wall_height: float = 2.5  # of the walls, pillars and partitions (floor to ceiling)
    n_pillars: int = 3  # round obstacles placed at random
    pillar_radius: float = 0.25  # of each pillar
    n_distractors: int = 2  # boxes of the target's footprint in other colours, as tall as the walls
    n_partitions: int = 0  # interior wall segments that occlude the target (2 made navigation need > 500k steps)
    partition_length: float = 2.5  # of each interior wall segment
    target_size: float = 0.6  # footprint side of the target (and distractor) boxes
    # The target is a low crate below the flight altitude; everything else stands floor to ceiling.
    # Depth cannot see colour: with distractors of the target's very shape (world 1) a depth agent
    # could only guess (zero-shot 27 %); with distractors twice a 1 m target's height (world 2) depth
    # from scratch still found the target in at most 24 % of episodes after 500k steps. A crate
    # seen from above, against the floor, is the one object whose top edge depth sees (world 3).
    box_height: float = 0.6  # the target box's height
    distractor_height: float = 2.5  # of the distractor boxes
    min_start_distance: float = 2.0  # from the drone's start to the target's centre
    max_steps: int = 200  # agent steps before truncation
    altitude: float = 1.0  # flight altitude above the floor
    forward_speed: float = 1.0  # m/s commanded by the forward actions
    yaw_rate: float = 90.0  # deg/s commanded by the yaw actions
    agent_hz: int = 10  # actions per second (one env step each)
    control_hz: int = 60  # the onboard (cascaded) controller's rate; must divide physics_hz
    physics_hz: int = 240  # pybullet's step rate
    # Camera (forward, gimbal-levelled, 4:3 field of view like the paper's 640x480 sensor).
    fov_deg: float = 60.0  # vertical; horizontal is wider by the 4:3 aspect
    depth_range: float = 10.0  # far plane: depth maps linearly onto 0..255 over [0, depth_range]
    image_size: int = 84  # side of the square camera image, in pixels
    # Target-search observations are the last `frame_stack` images, oldest first, along the
    # channels. With one frame the source's turn towards an unseen target cannot be predicted
    # (zero-shot success 64 %, 300 episodes); with 3 the agent sees which way it turns (84 %).
    frame_stack: int = 3
    # Reward (the same for every task, computed from the simulator state).
    success_bonus: float = 10.0  # added on reaching the target
    collision_penalty: float = 10.0  # subtracted on a collision or a flip
    time_penalty: float = 0.01  # subtracted every agent step
    progress_scale: float = 1.0  # per metre of distance to the target gained
    success_distance: float = 0.2  # drone centre to the target box surface

    def __post_init__(self) -> None:
        positive = [
            "room_size", "wall_height", "pillar_radius", "partition_length", "target_size",
            "box_height", "distractor_height", "altitude", "forward_speed", "agent_hz", "control_hz", "physics_hz",
            "fov_deg", "depth_range", "image_size", "max_steps", "success_distance",
        ]
        for name in positive:
            check_number(f"EnvConfig.{name}", getattr(self, name))
        for name in ["n_pillars", "n_distractors", "n_partitions"]:
            check_count(f"EnvConfig.{name}", getattr(self, name), zero=True)
        for name in ["min_start_distance", "yaw_rate", "success_bonus", "collision_penalty",
                     "time_penalty", "progress_scale"]:
            check_number(f"EnvConfig.{name}", getattr(self, name), zero=True)
        if self.fov_deg >= 170:
            raise ConfigError(f"EnvConfig.fov_deg must be below 170, got {self.fov_deg}")
        if self.physics_hz % self.control_hz or self.control_hz % self.agent_hz:
            raise ConfigError(
                "EnvConfig.control_hz must divide physics_hz and agent_hz must divide control_hz, "
                f"got physics_hz={self.physics_hz} control_hz={self.control_hz} agent_hz={self.agent_hz}"
            )
        # The drone may fly higher than the target (success is measured horizontally), never over obstacles.
        if self.altitude >= min(self.wall_height, self.distractor_height):
            raise ConfigError(
                f"EnvConfig.altitude ({self.altitude}) must be below wall_height and distractor_height"
            )
        if self.depth_range * 1000 > 65535:
            raise ConfigError(f"EnvConfig.depth_range must be at most 65.535 m (uint16 mm), got {self.depth_range}")
        check_count("EnvConfig.frame_stack", self.frame_stack)
        # Upper bounds where a larger value is a typo that would exhaust memory or overflow the geometry.
        for name, most in (("room_size", 100.0), ("image_size", 512), ("frame_stack", MAX_FRAME_STACK),
                           ("max_steps", 100_000),
                           ("n_pillars", 1000), ("n_distractors", 1000), ("n_partitions", 1000),
                           ("physics_hz", 10_000), ("wall_height", 100.0)):
            if getattr(self, name) > most:
                raise ConfigError(f"EnvConfig.{name} must be at most {most}, got {getattr(self, name)!r}")
        if self.image_size < 36:
            raise ConfigError(f"EnvConfig.image_size must be at least 36 (NatureCNN), got {self.image_size}")
        # Every object claims a disc of its footprint plus half the clearance between neighbours
        # (0.6 m); half the floor is the most they may take, or rejection sampling stalls.
        clearance = 0.3
        free = self.room_size ** 2
        discs = {
            "n_pillars": self.n_pillars * math.pi * (self.pillar_radius + clearance) ** 2,
            "n_distractors": self.n_distractors * math.pi * (self.target_size / math.sqrt(2) + clearance) ** 2,
            "n_partitions": self.n_partitions * (self.partition_length + clearance) * 2 * clearance,
        }
        target = math.pi * (self.target_size / math.sqrt(2) + clearance) ** 2
        if sum(discs.values()) + target > 0.5 * free:
            worst = max(discs, key=discs.get)
            raise ConfigError(
                f"EnvConfig.{worst}: the obstacles ({self.n_pillars} pillars, {self.n_distractors} "
                f"distractors, {self.n_partitions} partitions) do not fit a {self.room_size} m room"
            )
        if self.min_start_distance > 0.8 * (self.room_size - 1.0):
            raise ConfigError(
                f"EnvConfig.min_start_distance ({self.min_start_distance}) does not fit a "
                f"{self.room_size} m room"
            )
        if self.partition_length > self.room_size - 2.0 and self.n_partitions:
            raise ConfigError(f"EnvConfig.partition_length ({self.partition_length}) does not fit the room")

    @property
    def far_mm(self) -> int:
        return int(round(self.depth_range * 1000))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnvConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"EnvConfig: unknown field(s) {unknown}")
        if "distractor_height" not in data:  # written before distractors grew (up to revision 9fe78e8)
            data = {**data, "distractor_height": data.get("box_height", cls.box_height)}
        return cls(**data)


def recorded_world(data: Any, where: str) -> EnvConfig:
    """The world a file recorded (a manifest's or a model card's env_config), read strictly: an object
    with every EnvConfig field, each checked by EnvConfig. A file without its world must not silently
    fly or train in the default one."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: env_config is {data!r}, not the recorded world (an object of EnvConfig's "
                          "fields)")
    legacy = {"distractor_height"}  # absent before distractors grew (from_dict fills it)
    missing = [f.name for f in dataclasses.fields(EnvConfig) if f.name not in data and f.name not in legacy]
    if missing:
        raise ConfigError(f"{where}: env_config has no {', '.join(missing)}; the file does not say which world "
                          "it was made in")
    ints = [f.name for f in dataclasses.fields(EnvConfig) if f.type in ("int", int)]
    wrong = [k for k in ints if k in data and (not isinstance(data[k], int) or isinstance(data[k], bool))]
    if wrong:
        raise ConfigError(f"{where}: env_config's {', '.join(wrong)} must be integers, got "
                          f"{', '.join(repr(data[k]) for k in wrong)}")
    try:
        return EnvConfig.from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
    except (TypeError, ValueError, OverflowError) as err:
        raise ConfigError(f"{where}: env_config is not a valid world ({err})") from None


def world_diff(a: EnvConfig, b: EnvConfig) -> dict[str, tuple[Any, Any]]:
    """The fields where two configs' worlds differ: {name: (a's value, b's value)}. `frame_stack`
    is the agent's observation, not the world: one dataset or world serves any stack depth."""
    da, db = a.to_dict(), b.to_dict()
    return {k: (v, db[k]) for k, v in da.items() if db[k] != v and k != "frame_stack"}


LADDER = ("default", "medium", "hard")  # the worlds of the ladder (reports/lab/ladder.md, Fig. 5), easiest first


def env_config(preset: str | EnvConfig | dict | None = None, **overrides: Any) -> EnvConfig:
    """Resolve a preset name, a dict or an EnvConfig, then apply overrides."""
    if preset is None:
        base = PRESETS["default"].env
    elif isinstance(preset, EnvConfig):
        base = preset
    elif isinstance(preset, dict):
        base = EnvConfig.from_dict(preset)
    elif preset in PRESETS:
        base = PRESETS[preset].env
    else:
        raise ConfigError(f"unknown preset {preset!r}; choose from {list(PRESETS)}")
    if overrides:
        base = dataclasses.replace(base, **overrides)
    return base


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters shared by baselines and fine-tuning (so the two compare like for like)."""

    n_envs: int = 8  # in subprocesses: more envs batch the policy's forward pass, which dominates rollouts
    n_steps: int = 512  # per env: one iteration = n_envs * n_steps = 4,096 env steps (RLlib's default batch)
    batch_size: int = 256  # minibatch size of the update
    n_epochs: int = 4  # passes over each rollout in the update
    learning_rate: float = 3e-4  # Adam's, constant
    gamma: float = 0.99  # discount factor
    gae_lambda: float = 0.95  # GAE's lambda (bias against variance of the advantages)
    clip_range: float = 0.2  # PPO's clip of the probability ratio
    ent_coef: float = 0.01  # weight of the entropy bonus in the loss
    vf_coef: float = 0.5  # weight of the value loss
    max_grad_norm: float = 0.5  # gradient norm clipped to this
    target_kl: float | None = None  # stop an update's epochs early past this KL (SB3's target_kl)
    success_threshold: float = 0.9  # the stopping rule: an iteration's success rate at or above this
    patience: int = 5  # consecutive iterations at or above the threshold
    max_steps: int = 1_000_000  # env step budget: the run stops here, not converged, if the rule is not met
    share_features: bool = False  # one CNN for the actor and the critic (False: two, as the paper's psi and phi)

    def __post_init__(self) -> None:
        for name in ("n_envs", "n_steps", "batch_size", "n_epochs", "patience", "max_steps"):
            check_count(f"PPOConfig.{name}", getattr(self, name))
        check_rate("PPOConfig.learning_rate", self.learning_rate)
        for name in ("clip_range", "max_grad_norm"):
            check_number(f"PPOConfig.{name}", getattr(self, name))
        for name in ("ent_coef", "vf_coef"):
            check_number(f"PPOConfig.{name}", getattr(self, name), zero=True)
        for name in ("gamma", "gae_lambda", "success_threshold"):  # a threshold of 0: every iteration counts
            if not (check_number(f"PPOConfig.{name}", getattr(self, name), zero=name == "success_threshold") <= 1):
                raise ConfigError(f"PPOConfig.{name} must be at most 1, got {getattr(self, name)!r}")
        if self.target_kl is not None:
            check_number("PPOConfig.target_kl", self.target_kl)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Phase 2 beyond the paper (the dagger method's): the least fall of the summed validation MSE that
# resets the patience, where the paper's rule counts any fall (0). Replayed on the six
# benchmark pre-trainings of 2026-12-13 (reports/lab/calibration.md), 0.02 leaves five stopping at the same
# epoch with the same checkpoint and stops RGB seed 1 at 75 epochs instead of 246 (gains under 1 %
# each kept resetting the paper's rule, which counts any fall), zero-shot 68 % against 66 %.
MIN_DELTA = 0.02

# A target network: a registered name (policies.ARCHITECTURES: "nature_cnn", "impala") or the import path
# "package.module:Class" of any SB3 BaseFeaturesExtractor (policies.architecture resolves it).
Arch = str
LEARNING_RATE = 5e-4  # the paper's alpha: Adam's rate in Phase 2


@dataclass(frozen=True)
class PretrainConfig:
    """Phase 2's settings (`pretrain`): the paper's fit (Adam, MSE losses, early stopping), the machine it runs
    on and the evaluation after it; then what goes beyond the paper, each group its own dataclass (aids.py):
    `aids` to the fit and the relabel `rounds` after it, all off by default. config.json records them flat
    (`to_dict`, `from_dict`), under the names runs have always recorded."""

    # the target's network: nature_cnn, impala (IMPALA's deeper residual CNN), or package.module:Class
    arch: Arch = "nature_cnn"
    max_epochs: int = 1000  # upper bound on the fit's epochs (early stopping ends it first)
    patience: int = 30  # the paper's early stopping on the validation loss
    min_delta: float = 0.0  # the least fall of the validation loss that resets the patience (0: any, the paper's)
    learning_rate: float = LEARNING_RATE  # Adam's (peak) rate, the paper's alpha
    batch_size: int = 256  # samples per minibatch
    # "auto": bfloat16 autocast where the device computes in it natively (a CUDA GPU that supports it, a CPU
    # with AVX512-BF16 or AMX: 2.4x faster there), else float32, since a CPU without them emulates bfloat16
    # 9-15x slower than float32 (reports/lab/phase2.md, "Precision"). Or either by name.
    precision: Literal["auto", "bf16-mixed", "32-true"] = "auto"
    accelerator: Literal["auto", "cpu", "gpu", "cuda"] = "auto"  # Lightning's: a GPU where there is one
    # Lightning's DDP (docs/scaling.md), recorded only where it is not one device:
    devices: int = 1  # processes per node, each fitting a disjoint share of every epoch (rank 0 writes the run)
    num_nodes: int = 1  # machines, each with `devices` processes
    strategy: Literal["auto", "ddp"] = "auto"  # auto: one device, or ddp where there are several
    # The frames in memory if they take at most this many GB, else read from disk per batch (the same batches):
    # Phase 2's memory then no longer grows with the dataset's frames (data.cache). None: half the memory
    # the system has available when the fit starts (divided among the ranks of a DDP fit)
    max_memory_gb: float | None = None
    eval_episodes: int = 100  # the pre-trained agent's success rate (Table 5); 0: none
    aids: PretrainAids = PretrainAids()  # beyond the paper: the fit's aids (off: the paper's fit)
    rounds: Rounds = Rounds()  # beyond the paper: relabel rounds after the fit (count 0: the paper's Phase 2)

    def __post_init__(self) -> None:
        if not isinstance(self.arch, str) or not self.arch:
            raise ConfigError(f"pretrain arch must be a registered architecture's name or package.module:Class, "
                              f"got {self.arch!r}")
        check_rate("pretrain learning_rate", self.learning_rate)
        check_number("pretrain min_delta", self.min_delta, zero=True)
        if self.max_memory_gb is not None:
            check_number("pretrain max_memory_gb", self.max_memory_gb)
        for name in ("max_epochs", "batch_size", "patience", "devices", "num_nodes"):
            check_count(f"pretrain {name}", getattr(self, name))
        if not isinstance(self.eval_episodes, int) or self.eval_episodes < 0:
            raise ConfigError(f"pretrain eval_episodes must be a non-negative integer, got {self.eval_episodes!r}")
        if self.strategy not in ("auto", "ddp"):
            raise ConfigError(f"pretrain strategy must be auto or ddp, got {self.strategy!r}")
        for name, kind in (("aids", PretrainAids), ("rounds", Rounds)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f"pretrain {name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if self.rounds.count and self.devices * self.num_nodes > 1:
            raise ConfigError(f"pretrain rounds.count {self.rounds.count}: relabel rounds fly on one machine; "
                              "give --devices 1 --num-nodes 1, or no rounds")
        limit = min(self.aids.schedule_epochs, self.rounds.epochs)
        if self.aids.warmup_epochs >= limit:
            raise ConfigError(f"pretrain aids.warmup_epochs must be below aids.schedule_epochs and rounds.epochs "
                              f"({limit}), got {self.aids.warmup_epochs!r}")

    def to_dict(self) -> dict[str, Any]:
        """The settings as config.json records them: one flat dict, the rounds' under their recorded names."""
        one = {"devices": 1, "num_nodes": 1, "strategy": "auto"}  # one device: recorded as before DDP was
        flat = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("aids", "rounds")
                and not (f.name in one and getattr(self, f.name) == one[f.name])}
        return {**flat, **dataclasses.asdict(self.aids),
                **{Rounds.RECORDED[k]: v for k, v in dataclasses.asdict(self.rounds).items()}}

    @classmethod
    def from_dict(cls, recorded: dict[str, Any]) -> PretrainConfig:
        """The settings a config.json records (`to_dict`); a setting it does not name (a run recorded before
        that setting was) takes its default, and keys that are no setting (the run's dataset, seed) are left."""
        names = {f.name for f in dataclasses.fields(cls)} - {"aids", "rounds"}
        aids = {f.name for f in dataclasses.fields(PretrainAids)}
        rounds = {v: k for k, v in Rounds.RECORDED.items()}
        return cls(**{k: v for k, v in recorded.items() if k in names},
                   aids=PretrainAids(**{k: v for k, v in recorded.items() if k in aids}),
                   rounds=Rounds(**{rounds[k]: v for k, v in recorded.items() if k in rounds}))


# Phase 1 writes a shard per EPISODES_PER_SHARD episodes; a relabel round k of a seed flies the
# k-th block of ROUND_SEEDS world seeds of that seed's 100,000.
EPISODES_PER_SHARD, ROUND_SEEDS = 10, 10_000


@dataclass(frozen=True)
class CollectConfig:
    """Phase 1's settings (`collect`), as the dataset's manifest records them: what makes a dataset
    its bytes (episodes, world seeds, how actions are drawn, shards). The processes that fly them
    (`workers`, Ray) are not among them: every episode has its own world seed."""

    episodes: int = 300  # episodes to fly, each in its own world
    seed: int = 0  # selects the block of collection world seeds (a seed's 100,000)
    round_index: int = 0  # with an actor: relabel round k (1-9) flies the k-th block of its seeds
    deterministic: bool = False  # the flying agent's argmax instead of a sample of its policy
    # With an actor: the chance that a step's action is the source's instead (beta-DAgger's mixture,
    # Ross et al. 2011); every state is labelled by the source either way. 0: the actor flies alone
    beta: float = 0.0
    episodes_per_shard: int = EPISODES_PER_SHARD  # episodes per MCAP file of the dataset

    def __post_init__(self) -> None:
        for name in ("episodes", "episodes_per_shard"):
            check_count(f"collect {name}", getattr(self, name))
        # A seed's block of 100,000 collection worlds ends where the evaluation worlds begin (SEED_BASE).
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed <= 9:
            raise ConfigError(f"collect seed must be an integer from 0 to 9 (its block of collection worlds), "
                              f"got {self.seed!r}")
        check_fraction("collect beta", self.beta)
        if not isinstance(self.round_index, int) or not 0 <= self.round_index <= 9 or (
                self.round_index and self.episodes > ROUND_SEEDS):
            raise ConfigError(f"collect round {self.round_index!r} of {self.episodes} episodes: rounds are 0-9, "
                              f"of at most {ROUND_SEEDS:,} episodes")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Preset:
    """A named world and what goes with it (`--config NAME` of every command): its EnvConfig and
    the changes it makes to PPO's settings and Phase 2's."""

    env: EnvConfig
    ppo: dict[str, Any] = dataclasses.field(default_factory=dict)  # PPOConfig fields
    pretrain: dict[str, Any] = dataclasses.field(default_factory=dict)  # PretrainConfig fields


PRESETS: dict[str, Preset] = {
    # A small, quick world for tests and `make smoke`: episodes end in a few dozen steps, and the
    # grid on it stays tiny (its Phase 2 settings win over a method's, e.g. dagger's rounds).
    "tiny": Preset(EnvConfig(room_size=4.0, n_pillars=1, n_distractors=0, n_partitions=0, min_start_distance=1.2,
                             max_steps=40),
                   ppo=dict(n_envs=1, n_steps=128, batch_size=64, n_epochs=2, max_steps=256),
                   pretrain=dict(max_epochs=2, eval_episodes=2, rounds=dict(episodes=3, epochs=2))),
    "default": Preset(EnvConfig()),
    # The difficulty ladder (reports/lab/ladder.md): what makes search hard for PPO from scratch (a larger
    # room, the target farther from the start, more pillars and distractors, partitions that hide
    # it), with the source still flying to the target from its distance and bearing.
    "medium": Preset(EnvConfig(room_size=8.0, n_pillars=4, n_distractors=3, min_start_distance=3.0, max_steps=300)),
    "hard": Preset(EnvConfig(room_size=10.0, n_pillars=6, n_distractors=4, n_partitions=2, partition_length=3.0,
                             min_start_distance=4.0, max_steps=400),
                   ppo=dict(max_steps=2_000_000)),  # the budget within which PPO from scratch must meet the rule
}


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {list(PRESETS)}")
    return PRESETS[name]


# Phase 3 starts from a good policy: smaller, KL-bounded steps so the first updates, made while
# the critic still adapts, do not wreck it, and little entropy bonus so it does not flatten it.
FINETUNE_OVERRIDES: dict[str, Any] = dict(learning_rate=1e-4, ent_coef=0.001, target_kl=0.03)


# The grid's source agent trains on past the stopping rule, until this success rate holds for the
# rule's 5 iterations: a better teacher lifted every sensor's pre-trained agent (reports/lab/dagger.md, "A better
# teacher": depth seed 0, 79 to 90 % zero-shot). The navigation baseline (PPO from scratch) keeps the rule.
SOURCE_SUCCESS_THRESHOLD = 0.96


def ppo_config(name: str = "default", **overrides: Any) -> PPOConfig:
    """PPO's settings under a preset, then `overrides` (None: the preset's)."""
    return PPOConfig(**{**preset(name).ppo, **{k: v for k, v in overrides.items() if v is not None}})


def pretrain_config(name: str = "default", **method: Any) -> PretrainConfig:
    """Phase 2's settings under a preset, over a method's (`method`, e.g. methods.DAGGER's rounds): the preset
    wins, so that the tiny world's grid keeps its rounds tiny."""
    return with_changes(with_changes(PretrainConfig(), method, "pretrain"), preset(name).pretrain, f"preset {name}")


__all__ = ["CollectConfig", "EPISODES_PER_SHARD", "ROUND_SEEDS", "ENV_IDS", "LADDER", "SOURCE_SUCCESS_THRESHOLD",
           "WORKERS", "SENSORS", "TASKS", "EnvConfig", "PPOConfig", "PretrainConfig", "MIN_DELTA",
           "LEARNING_RATE", "PRESETS", "Preset", "env_config", "ppo_config",
           "preset", "pretrain_config", "recorded_world"]
