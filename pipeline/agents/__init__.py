"""The agents: the networks (SB3 actor-critic policies and the registry of target architectures) and
their checkpoints (an SB3 zip with its card: saved, loaded for a task and a device)."""
