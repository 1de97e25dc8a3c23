"""The networks (dronekt.pipeline.agents.policies): which policy each task gets, the shared preprocessing,
and the temperature that sharpens a saved policy, on real SB3 policies."""

import pytest
import torch
from stable_baselines3.common.preprocessing import preprocess_obs

from dronekt.pipeline.agents.policies import (
    ImpalaCNN,
    NatureCNNChannelsLast,
    TargetCnnPolicy,
    logits_and_value,
    policy_spec,
    preprocess,
    sharpen,
)
from dronekt.pipeline.config import env_config
from dronekt.pipeline.errors import ConfigError
from dronekt.pipeline.phases.fit import build_policy


def _obs(policy, n=6):
    return torch.randint(0, 256, (n, *policy.observation_space.shape), dtype=torch.uint8,
                         generator=torch.Generator().manual_seed(1))


def test_each_task_gets_its_network_and_a_wrong_one_is_refused():
    assert policy_spec("navigation")[0] == "MlpPolicy"
    policy, kwargs = policy_spec("search-depth", "impala", share_features=True)
    assert policy is TargetCnnPolicy and kwargs["features_extractor_class"] is ImpalaCNN
    assert kwargs["share_features_extractor"] is True
    assert policy_spec("search-rgb")[1]["features_extractor_class"] is NatureCNNChannelsLast
    with pytest.raises(ConfigError, match="navigation task uses the 'mlp'"):
        policy_spec("navigation", "impala")
    with pytest.raises(ConfigError, match="unknown architecture 'resnet'"):
        policy_spec("search-rgb", "resnet")


@pytest.mark.parametrize("arch", ["nature_cnn", "impala"])
def test_both_architectures_give_256_features_for_actor_and_critic(arch):
    policy = build_policy("search-rgbd", env_config("tiny"), arch, 0).policy
    with torch.no_grad():
        pi, vf = policy.extract_features(_obs(policy))
    assert pi.shape == vf.shape == (6, 256)
    assert policy.pi_features_extractor is not policy.vf_features_extractor  # the paper's psi and phi


def test_the_shared_preprocessing_is_sb3s_bit_for_bit():
    policy = build_policy("search-rgb", env_config("tiny"), "nature_cnn", 0).policy
    obs = _obs(policy)
    assert torch.equal(preprocess(policy, obs), preprocess_obs(obs, policy.observation_space))


def test_a_temperature_sharpens_the_actions_and_keeps_argmax_and_value():
    policy = build_policy("search-depth", env_config("tiny"), "nature_cnn", 0).policy
    obs = _obs(policy)
    with torch.no_grad():
        logits, value = logits_and_value(policy, obs)
        sharpen(policy, 0.5)
        sharp, sharp_value = logits_and_value(policy, obs)
    assert torch.allclose(sharp, logits / 0.5, atol=1e-5) and torch.equal(sharp_value, value)
    assert torch.equal(sharp.argmax(-1), logits.argmax(-1))
    entropy = torch.distributions.Categorical(logits=logits).entropy()
    assert (torch.distributions.Categorical(logits=sharp).entropy() < entropy).all()
    with pytest.raises(ConfigError, match="temperature"):
        sharpen(policy, 0.0)
