"""Bring your own network: a features extractor defined only here pre-trains from a dataset by its import
path, loads into PPO and fine-tunes, through the Python API."""

import gymnasium as gym
import pytest
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

import dronekt
from dronekt.pipeline.agents.policies import architecture
from dronekt.pipeline.errors import ConfigError


class TinyCNN(BaseFeaturesExtractor):
    """One strided convolution and a linear layer: the smallest network the phases can train."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 256) -> None:
        super().__init__(observation_space, features_dim)
        self.conv = nn.Sequential(nn.Conv2d(observation_space.shape[0], 4, 8, stride=8), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.conv(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.conv(observations))


def test_a_network_defined_in_a_test_pretrains_and_finetunes_by_its_import_path(tiny_dataset, tmp_path):
    arch = f"{__name__}:TinyCNN"
    pre = dronekt.pretrain(tiny_dataset, "depth", tmp_path / "pre",
                           dronekt.PretrainConfig(arch=arch, max_epochs=2, eval_episodes=2))
    assert isinstance(pre, dronekt.PretrainResult) and pre.epochs >= 1
    assert pre.summary["arch"] == arch and 0 <= pre.success_rate <= 1
    fine = dronekt.finetune(pre.run_dir, tmp_path / "fine",
                            dronekt.PPOConfig(n_envs=1, n_steps=64, batch_size=32, n_epochs=1, max_steps=128))
    assert isinstance(fine, dronekt.FinetuneResult) and fine.total_timesteps > pre.summary["dataset_steps"]
    from dronekt.pipeline.agents.checkpoints import load_agent

    model, meta = load_agent(fine.run_dir)
    assert isinstance(model.policy.pi_features_extractor, TinyCNN) and meta["arch"] == arch
    flown = dronekt.evaluate(fine.run_dir, episodes=2)
    assert flown.episodes == 2 and 0 <= flown.success_rate <= 1


def test_a_registered_name_and_bad_paths():
    dronekt.register_architecture("tiny", TinyCNN)
    assert architecture("tiny") is TinyCNN
    for bad, match in (("nope", "unknown architecture 'nope'"), ("no.such.module:X", "cannot import it"),
                       (f"{__name__}:test_a_registered_name_and_bad_paths", "not an SB3 BaseFeaturesExtractor")):
        with pytest.raises(ConfigError, match=match):
            architecture(bad)
    with pytest.raises(ConfigError, match="not an SB3 BaseFeaturesExtractor"):
        dronekt.register_architecture("x", int)
