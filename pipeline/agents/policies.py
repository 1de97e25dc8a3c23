"""The networks: the paper's FCN (source) and CNNs (targets), all as SB3 actor-critic policies.

One function builds a policy for PPO; Phase 2 pre-trains the very same object, so its
weights load into PPO as they are.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticCnnPolicy, BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from torch import nn

from dronekt.pipeline.checks import check_number
from dronekt.pipeline.config import Arch
from dronekt.pipeline.errors import ConfigError


class NatureCNNChannelsLast(NatureCNN):
    """SB3's NatureCNN, unchanged but for the memory layout: channels-last convolutions take
    oneDNN's fast path on CPUs. Training samples/s on 3 stacked RGB frames, 2 threads: 619 as
    SB3 has it, 885 with channels-last input, 1,077 with channels-last weights too (which
    build_model sets after SB3's orthogonal initialisation, as that cannot write them)."""

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return super().forward(observations.contiguous(memory_format=torch.channels_last))


class ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv1(torch.relu(self.conv0(torch.relu(x))))


class ImpalaCNN(BaseFeaturesExtractor):
    """The IMPALA residual CNN (Espeholt et al. 2018): 3 stages of conv, max-pool, 2 residual blocks."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 256,
                 channels: tuple[int, ...] = (16, 32, 32)) -> None:
        super().__init__(observation_space, features_dim)
        layers: list[nn.Module] = []
        n_in = observation_space.shape[0]
        for c in channels:
            layers += [nn.Conv2d(n_in, c, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1),
                       ResidualBlock(c), ResidualBlock(c)]
            n_in = c
        layers += [nn.ReLU(), nn.Flatten()]
        self.cnn = nn.Sequential(*layers)
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations.contiguous(memory_format=torch.channels_last)))


# The registered target networks, by the names `--arch` takes; register_architecture adds one.
ARCHITECTURES: dict[str, type[BaseFeaturesExtractor]] = {"nature_cnn": NatureCNNChannelsLast, "impala": ImpalaCNN}
ARCHS = tuple(ARCHITECTURES)  # the built-in ones, in the order benchmarks time them


def register_architecture(name: str, extractor: type[BaseFeaturesExtractor]) -> None:
    """Make `extractor` (an SB3 BaseFeaturesExtractor taking the observation space and `features_dim`) the
    target network `name` of every phase (`--arch NAME` in this process)."""
    if not (isinstance(extractor, type) and issubclass(extractor, BaseFeaturesExtractor)):
        raise ConfigError(f"architecture {name!r}: {extractor!r} is not an SB3 BaseFeaturesExtractor")
    ARCHITECTURES[name] = extractor


def architecture(arch: Arch) -> type[BaseFeaturesExtractor]:
    """The features extractor of `arch`: a registered name, or "package.module:Class" imported here (the
    module must be importable wherever the saved agent is loaded again, as SB3 pickles the class by name)."""
    if arch in ARCHITECTURES:
        return ARCHITECTURES[arch]
    if not isinstance(arch, str) or ":" not in arch:
        raise ConfigError(f"unknown architecture {arch!r}; choose from {list(ARCHITECTURES)} or give "
                          "package.module:Class of an SB3 BaseFeaturesExtractor")
    module_name, _, class_name = arch.partition(":")
    try:
        extractor = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError, ValueError) as err:
        raise ConfigError(f"architecture {arch!r}: cannot import it ({err})") from None
    if not (isinstance(extractor, type) and issubclass(extractor, BaseFeaturesExtractor)):
        raise ConfigError(f"architecture {arch!r}: {extractor!r} is not an SB3 BaseFeaturesExtractor")
    return extractor


def policy_spec(task: str, arch: str | None = None,
                share_features: bool = False) -> tuple[str | type[ActorCriticCnnPolicy], dict[str, Any]]:
    """(SB3 policy, policy_kwargs) for a task. Navigation: SB3's MlpPolicy as the paper's FCN of
    2x256; target search: TargetCnnPolicy."""
    if task == "navigation":
        if arch not in (None, "mlp"):
            raise ConfigError(f"the navigation task uses the 'mlp' architecture, got arch={arch!r}")
        return "MlpPolicy", {"net_arch": {"pi": [256, 256], "vf": [256, 256]}}
    extractor = architecture(arch or "nature_cnn")
    return TargetCnnPolicy, {"features_extractor_class": extractor,
                         "features_extractor_kwargs": {"features_dim": 256},
                         "share_features_extractor": share_features,
                         "net_arch": {"pi": [], "vf": []}}


def preprocess(policy, obs: torch.Tensor) -> torch.Tensor:
    """SB3's `preprocess_obs`, made once for actor and critic (SB3's `extract_features` repeats it
    for each) and on uint8 images in the convolutions' channels-last layout, so that the float
    copy is made in that layout. The values are SB3's, bit for bit: uint8 -> float, / 255.

    Under bfloat16 autocast (Phase 2) images go from uint8 straight to bfloat16: the float32 copy,
    its division and autocast's cast back cost more than the convolutions (RGB-D: 75 % of the
    forward pass, `torch.profiler`)."""
    if is_image_space(policy.observation_space) and policy.normalize_images:
        kind = obs.device.type  # autocast is per device type: the CPU's here, CUDA's on a GPU
        bf16 = torch.is_autocast_enabled(kind) and torch.get_autocast_dtype(kind) == torch.bfloat16
        if obs.dim() == 4:
            obs = obs.contiguous(memory_format=torch.channels_last)
        return obs.to(torch.bfloat16 if bf16 else torch.float32, copy=True).div_(255.0)
    return preprocess_obs(obs, policy.observation_space, normalize_images=policy.normalize_images)


class TargetCnnPolicy(ActorCriticCnnPolicy):
    """SB3's CnnPolicy, but for the one `preprocess` shared by actor and critic. In a PPO update on
    3 stacked RGB frames, SB3's two float32 copies, their divisions and the channels-last copies of
    float images took 35 % of the seconds (`torch.profiler`: aten::copy_ and aten::div). On the
    same rollout this policy's update took 18.4 and 19.2 s against SB3's 27.3 and 27.7 s, and
    ended with the same weights (`dronekt speed ppo --task search-rgb`)."""

    def extract_features(self, obs: torch.Tensor, features_extractor: BaseFeaturesExtractor | None = None):
        x = preprocess(self, obs)
        if self.share_features_extractor:
            return (features_extractor or self.features_extractor)(x)
        return self.pi_features_extractor(x), self.vf_features_extractor(x)


def logits_and_value(policy, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The raw action logits (before Softmax) and the value of a batch of observations.

    `obs` is what `policy.obs_to_tensor` returns (channels first for images, not normalised); the
    policy's own `extract_features` preprocesses it (once, for a TargetCnnPolicy).
    """
    _, logits, value = features_logits_and_value(policy, obs)
    return logits, value


def policy_outputs(model, obs: np.ndarray) -> tuple[np.ndarray, float]:
    """Raw logits and value of one observation."""
    with torch.no_grad():
        tensor, _ = model.policy.obs_to_tensor(obs)
        logits, value = logits_and_value(model.policy, tensor)
    return logits[0].cpu().numpy().astype(np.float32), float(value[0])


def policy_logits(model, obs: np.ndarray) -> np.ndarray:
    """Raw logits of one observation: policy_outputs' logits, bit for bit, without the critic's network."""
    with torch.no_grad():
        tensor, _ = model.policy.obs_to_tensor(obs)
        return action_logits(model.policy, tensor)[0].cpu().numpy().astype(np.float32)


def sample_action(logits: np.ndarray, rng: np.random.Generator) -> int:
    """A draw from softmax(logits) with `rng`: the same generator draws the same actions."""
    z = logits.astype(np.float64) - logits.max()
    probs = np.exp(z) / np.exp(z).sum()
    return int(rng.choice(len(probs), p=probs))


def features_logits_and_value(policy, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The actor's features, the raw action logits and the value (as logits_and_value)."""
    features = policy.extract_features(obs)
    if policy.share_features_extractor:
        latent_pi, latent_vf = policy.mlp_extractor(features)
        actor_features = features
    else:
        latent_pi = policy.mlp_extractor.forward_actor(features[0])
        latent_vf = policy.mlp_extractor.forward_critic(features[1])
        actor_features = features[0]
    return actor_features, policy.action_net(latent_pi), policy.value_net(latent_vf).squeeze(-1)


def action_logits(policy, obs: torch.Tensor) -> torch.Tensor:
    """The raw action logits alone, as features_logits_and_value computes them: where actor and critic
    have a network each (the default), the critic's is not run."""
    if policy.share_features_extractor:
        features = policy.extract_features(obs)
    elif isinstance(policy, TargetCnnPolicy):
        features = policy.pi_features_extractor(preprocess(policy, obs))
    else:  # SB3's own policies: the actor's half of their extract_features
        features = BasePolicy.extract_features(policy, obs, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


@torch.no_grad()
def sharpen(policy, temperature: float) -> None:
    """Scale the action head by 1 / temperature, in place: the policy then samples from
    softmax(logits / temperature), sharper below 1, and its argmax and value do not change."""
    check_number("temperature", temperature)
    policy.action_net.weight.div_(temperature)
    policy.action_net.bias.div_(temperature)
