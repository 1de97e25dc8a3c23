"""Phase 3: PPO fine-tuning from the pre-trained policy and value networks (section 2.3).

Same stopping rule, run folder and files as a baseline, so the two compare like for like;
the summary adds the earlier phases' times so that Table 2's total is in one place.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from pipeline.config import FINETUNE_OVERRIDES, PPOConfig, env_config, ppo_config
from pipeline.pretrain import SENSORS
from pipeline.runinfo import read_json, sum_or_none, write_json
from pipeline.train import RunResult, load_agent, train


def pretrained_run(path: str | Path, sensor: str | None = None) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(model, meta, pre-training summary) of a Phase 2 run folder; refuses any other kind of run."""
    path = Path(path)
    summary_path = path / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"{summary_path}: no such file (give a `dronekt pretrain` run folder)")
    summary = read_json(summary_path)
    if summary.get("phase") != "pretrain":
        raise ValueError(f"{path}: not a pre-training run (its summary says task {summary.get('task')!r}, "
                         f"phase {summary.get('phase')!r}); fine-tuning starts from `dronekt pretrain` output")
    if sensor is not None and summary["sensor"] != sensor:
        raise ValueError(f"{path}: pre-trained for sensor {summary['sensor']!r} (task {summary['task']}), "
                         f"not {sensor!r}")
    model, meta = load_agent(path, task=summary["task"])
    return model, meta, summary


class CriticWarmup(BaseCallback):
    """For the first `iterations` PPO updates only the critic learns; the actor is frozen (PIRLNav,
    Ramrakhya et al. 2023). Phase 2's value head fits the source's values, which belong to the
    source's policy, not the target agent's; PPO's first advantages come from that critic, and a
    pre-trained actor updated with them loses what it was taught before the critic catches up.
    The frozen iterations fly and count like any other (steps, success, the stopping rule)."""

    def __init__(self, iterations: int) -> None:
        super().__init__()
        self.iterations = iterations
        self.updates = 0

    def actor_parameters(self) -> list:
        policy = self.model.policy
        parts = [policy.mlp_extractor.policy_net, policy.action_net]
        if not policy.share_features_extractor:  # a shared extractor is the critic's too: it keeps learning
            parts.append(policy.pi_features_extractor)
        return [p for part in parts for p in part.parameters()]

    def _on_rollout_end(self) -> None:  # just before each update
        self.updates += 1
        for p in self.actor_parameters():
            p.requires_grad_(self.updates > self.iterations)

    def _on_step(self) -> bool:
        return True


def finetune(pretrained: str | Path, seed: int, out: str | Path, ppo: PPOConfig | None = None,
             sensor: str | None = None, progress_bar: bool = False, callbacks=None, device: str = "auto",
             overwrite: bool = False, critic_warmup: int = 0) -> RunResult:
    """Phase 3 from a Phase 2 run folder. `critic_warmup` N > 0 freezes the actor for the first N
    iterations (CriticWarmup); 0, the default, is the paper's fine-tuning."""
    if not isinstance(critic_warmup, int) or isinstance(critic_warmup, bool) or critic_warmup < 0:
        raise ValueError(f"finetune critic_warmup must be a non-negative integer, got {critic_warmup!r}")
    model, meta, pre = pretrained_run(pretrained, sensor)
    if sensor is not None and SENSORS[sensor] != meta["task"]:
        raise ValueError(f"{pretrained}: a checkpoint of task {meta['task']}, not {SENSORS[sensor]}")
    cfg = env_config(meta["env_config"])
    ppo = ppo or ppo_config("default", **FINETUNE_OVERRIDES)
    warmup = [CriticWarmup(critic_warmup)] if critic_warmup else []
    result = train(meta["task"], seed, out, cfg, ppo, arch=meta["arch"], init_from=model, progress_bar=progress_bar,
                   extra_config={"phase": "finetune", "pretrained": str(pretrained), "critic_warmup": critic_warmup},
                   callbacks=[*warmup, *(callbacks or [])], device=device, overwrite=overwrite)
    s = result.summary
    collect_s = pre.get("collect_seconds") or 0.0
    s.update({
        "phase": "finetune", "method": "dagger" if critic_warmup or len(pre.get("rounds", [])) > 1 else "proposed",
        "pretrained": str(pretrained), "sensor": pre["sensor"], "critic_warmup": critic_warmup,
        "collect_seconds": collect_s, "pretrain_seconds": pre["wall_seconds"], "finetune_seconds": s["wall_seconds"],
        "total_seconds": round(collect_s + pre["wall_seconds"] + s["wall_seconds"], 3),
        "dataset_steps": pre["dataset_steps"], "finetune_timesteps": s["timesteps"],
        "total_timesteps": pre["dataset_steps"] + s["timesteps"],
        # CPU seconds of each phase (None where an input predates their recording): a noisy host moves them less.
        "collect_cpu_seconds": pre.get("collect_cpu_seconds"), "pretrain_cpu_seconds": pre.get("cpu_seconds"),
        "finetune_cpu_seconds": s["cpu_seconds"],
        "total_cpu_seconds": sum_or_none([pre.get("collect_cpu_seconds"), pre.get("cpu_seconds"), s["cpu_seconds"]]),
        "pretrain_epochs": pre["epochs"], "pretrain_policy_loss": pre["val_policy_loss"],
        "pretrain_value_loss": pre["val_value_loss"], "pretrain_success_rate": pre.get("success_rate"),
        "dataset_success_rate": pre.get("dataset_success_rate"),
    })
    write_json(result.run_dir / "summary.json", s)
    return result
