"""Bad input, one error type per part of the pipeline. Each message names the file or the setting
and says what is wrong; `dronekt` prints these in one line (exit code 2), and any other exception,
a bug, with its traceback. All are ValueErrors, so `except ValueError` still catches them."""


class DronektError(ValueError):
    """Bad input to dronekt: a setting, a file or a folder it cannot use as asked."""


class ConfigError(DronektError):
    """A setting out of range, an unknown preset, task, sensor, view or architecture."""


class DatasetError(DronektError):
    """A dataset folder or shard that cannot be read or written as asked (Phase 1, Phase 2's input)."""


class RunError(DronektError):
    """A run folder or checkpoint that cannot be used as asked (train, pretrain, finetune, evaluate)."""


class GridError(DronektError):
    """The benchmark grid and its report: runs under other settings, result files of other worlds, failed runs."""
