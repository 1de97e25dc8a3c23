"""The learning: PPO runs (the source, the baselines, Phase 3's engine), Phase 2 (its data module, its
fit, the relabel rounds that go beyond the paper, the run that ties them) and Phase 3's fine-tuning."""
