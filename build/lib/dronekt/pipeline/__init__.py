"""The three phases (collect, pretrain, finetune), PPO from scratch (train), the simulator, the
dataset and the benchmark grid. Nothing here is imported with the package: `dronekt.pipeline.config`
loads neither pybullet nor torch."""
