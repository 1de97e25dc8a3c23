"""The `dronekt` command: one subcommand per phase, plus datasets, visualisation and benchmarks.

Every subcommand is a frozen dataclass parsed by tyro: its flags are the dataclass's fields and
those of the phase's settings inside it (EnvConfig, PPOConfig, CollectConfig, PretrainConfig), so
each default is written once, in dronekt.pipeline.config, and `--config NAME` (a preset) sets the
defaults that the other flags then change.
"""

from __future__ import annotations

import errno
import os
import sys
from typing import Annotated, Union

import tyro

from dronekt.pipeline.cli.phases import Collect, Evaluate, Finetune, Pretrain, Train
from dronekt.pipeline.cli.tools import Benchmark, DatasetCmd, Repeat, Speed, VizCurves, VizEpisode, VizRollout, VizWorld
from dronekt.pipeline.config import FINETUNE_OVERRIDES, PRESETS, env_config, ppo_config, pretrain_config
from dronekt.pipeline.errors import DronektError

# `dronekt viz episode|rollout|curves|world`: a subcommand each, with its own --help.
Viz = Union[  # noqa: UP007 (tyro reads a Union of annotated dataclasses as subcommands)
    Annotated[VizEpisode, tyro.conf.subcommand("episode", prefix_name=False)],
    Annotated[VizRollout, tyro.conf.subcommand("rollout", prefix_name=False)],
    Annotated[VizCurves, tyro.conf.subcommand("curves", prefix_name=False)],
    Annotated[VizWorld, tyro.conf.subcommand("world", prefix_name=False)],
]


COMMANDS = {"train": Train, "evaluate": Evaluate, "collect": Collect, "dataset": DatasetCmd, "pretrain": Pretrain,
            "finetune": Finetune, "viz": Viz, "repeat": Repeat, "benchmark": Benchmark, "speed": Speed}


def _preset_name(argv: list[str]) -> str:
    """The `--config NAME` of a command line, read ahead of parsing: its preset gives the defaults that
    the command's other flags change (an unknown name is left to the parser to refuse)."""
    for arg, following in zip(argv, [*argv[1:], None]):
        flag, _, value = arg.partition("=")
        if flag == "--config" and (value or following) in PRESETS:
            return value or following
    return "default"


def defaults(name: str) -> dict[str, object]:
    """Each command's defaults under preset `name`: the world, PPO's and Phase 2's settings."""
    missing = tyro.MISSING
    return {"train": Train(task=missing, env=env_config(name), ppo=ppo_config(name)),
            "finetune": Finetune(pretrained=missing, ppo=ppo_config(name, **FINETUNE_OVERRIDES)),
            "pretrain": Pretrain(dataset=missing, sensor=missing, settings=pretrain_config(name))}


def parse(argv: list[str]):
    """The command line as one of COMMANDS' dataclasses (tyro exits on bad flags, as argparse does)."""
    preset_defaults = defaults(_preset_name(argv))
    commands = [Annotated[cls, tyro.conf.subcommand(name, prefix_name=False, **(
        {"default": preset_defaults[name]} if name in preset_defaults else {}))] for name, cls in COMMANDS.items()]
    return tyro.cli(Union[tuple(commands)], args=argv, prog="dronekt", description=__doc__.split("\n")[0])  # noqa: UP007 (a Union built at run time)


FULL = (errno.EFBIG, errno.ENOSPC, errno.EDQUOT)  # a disk or a file-size limit ran out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in argv if a in COMMANDS), "dronekt")
    try:
        command = parse(argv)
        command.run()
    except SystemExit as exit_:  # --help, or a flag the parser refused (it printed why)
        return exit_.code if isinstance(exit_.code, int) else 2
    except BrokenPipeError:  # the reader went away (`dronekt ... --help | head`): no traceback for that
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so that exit does not flush into it
        return 1
    except (DronektError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as err:
        # bad input (a setting, a file, a folder that cannot be written): one clear line; anything
        # else is a bug and shows its traceback
        print(f"dronekt {name}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno not in FULL:
            raise
        print(f"dronekt {name}: error: {err.strerror} writing {err.filename or 'a file'}; nothing half-written is "
              "kept: free space or lift the limit, then run the command again with --resume", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # What a phase finished is on disk (shards, checkpoints); the same command with --resume goes on.
        kept = {"collect": "the shards it finished", "evaluate": "nothing (an evaluation is flown again)"}.get(
            name, "the run's last checkpoint")
        print(f"dronekt {name}: interrupted; kept: {kept}; run the same command again with --resume to go on",
              file=sys.stderr)
        return 130
    return 0


__all__ = ["COMMANDS", "defaults", "main", "parse"]
