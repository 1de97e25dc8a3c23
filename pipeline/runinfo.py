"""What every output folder records so that it can be re-run: config, command, revision, machine."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from dronekt.pipeline.errors import RunError

# Disjoint ranges of world seeds.
SEED_BASE = {"train": 0, "collect": 1_000_000, "eval": 2_000_000, "relabel": 3_000_000,
             "heldout": 9_000_000}  # heldout: worlds no setting was chosen on (experiments.heldout)


def _checkout_revision() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (rev + ("-dirty" if dirty else "")) if rev else "unknown"


_REVISION = _checkout_revision()  # read when the code is imported: a long run keeps running this code


def git_revision() -> str:
    """The revision of the code this process runs (the checkout may move on during a long run)."""
    return _REVISION


def machine() -> dict[str, Any]:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "cpu_flags": speed_flags(), "python": platform.python_version(),
            "torch": torch.__version__, "platform": platform.platform()}


# The CPU features that change how fast the networks run: AVX2 is float32's vector width; AVX512-BF16
# and AMX compute bfloat16 natively (Phase 2 picks it there: `--precision auto`).
SPEED_FLAGS = {"avx2": "avx2", "avx512f": "avx512f", "avx512_bf16": "avx512_bf16", "amx_bf16": "amx_bf16"}


def speed_flags() -> list[str]:
    """Which of SPEED_FLAGS this machine's CPU has, from /proc/cpuinfo (empty where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [name for name, flag in SPEED_FLAGS.items() if flag in have]
    except OSError:
        pass
    return []


def machine_key(record: dict[str, Any] | None) -> str | None:
    """What makes two runs' seconds comparable: the CPU model, its speed flags and its cores (None where
    a run did not record its CPU's flags: an older file, compared with nothing)."""
    if not record or "cpu_flags" not in record:
        return None
    return f"{record.get('cpu')} [{' '.join(record['cpu_flags']) or 'no AVX2'}] x{record.get('cores')}"


def cpu_jiffies() -> tuple[int, int] | None:
    """(steal, total) CPU time since boot from /proc/stat (Linux), in jiffies. Steal is the time the
    hypervisor gave to other guests: on a shared VM it slows every phase without any change here."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def steal_fraction(start: tuple[int, int] | None, end: tuple[int, int] | None) -> float | None:
    """The share of the machine's CPU time stolen between two cpu_jiffies() readings (None if unknown)."""
    if start is None or end is None or end[1] <= start[1]:
        return None
    return round((end[0] - start[0]) / (end[1] - start[1]), 4)


def launched_rank(devices: int) -> int:
    """This process's global rank in a fit over several processes: 0 in the process a command started; each
    process that Lightning's DDP launcher starts runs the same command line again, with LOCAL_RANK (and, on
    the other nodes, NODE_RANK) set; torchrun sets RANK itself."""
    if "RANK" in os.environ:
        return int(os.environ["RANK"])
    return int(os.environ.get("NODE_RANK", 0)) * devices + int(os.environ.get("LOCAL_RANK", 0))


def cpu_seconds() -> float:
    """User + system CPU seconds so far of this process and every process below it: the live ones
    (env subprocesses, collection workers, which start from multiprocessing's fork server and so
    are not this process's own children) and the ended ones their parents reaped. Take the
    difference of two readings made while the workers are alive. Unlike wall seconds, a slower or
    shared host leaves these nearly as they are, so runs measured hours apart still compare."""
    import psutil

    total = 0.0
    me = psutil.Process()
    for proc in [me, *me.children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.Error:  # ended between the listing and the reading
            continue
        total += t.user + t.system + t.children_user + t.children_system
    return total


def sum_or_none(values: list[float | None]) -> float | None:
    """The sum, to the millisecond, or None if any value is unknown (e.g. not recorded by older runs)."""
    return None if None in values else round(sum(values), 3)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def weights_sha256(zip_path: str | Path) -> str:
    """An agent's identity: the sha256 of its weights (`policy.pth` inside SB3's zip). The zip's own
    bytes change with every training (SB3 stores the start time and episode timings in it); the
    weights do not: a source trained again with the same seed and code is the same agent."""
    try:
        with zipfile.ZipFile(zip_path) as z:
            return hashlib.sha256(z.read("policy.pth")).hexdigest()
    except (zipfile.BadZipFile, KeyError) as err:
        raise RunError(f"{zip_path}: not an SB3 checkpoint with policy.pth ({err})") from None


def agent_record(zip_path: str | Path) -> dict[str, str]:
    """What a dataset records of an agent it was flown or labelled by (with its task and arch)."""
    return {"path": str(zip_path), "sha256": sha256(zip_path), "weights_sha256": weights_sha256(zip_path)}


def same_agent(zip_path: str | Path, recorded: dict[str, Any]) -> bool:
    """Whether the checkpoint at `zip_path` is the agent of `recorded` (agent_record's): by its
    weights, or by the zip's bytes where only they were recorded (datasets before weights_sha256)."""
    if "weights_sha256" in recorded:
        return weights_sha256(zip_path) == recorded["weights_sha256"]
    return sha256(zip_path) == recorded["sha256"]


CARD_FIELDS = ("task", "view", "arch", "share_features", "env_config", "trained_from")


@dataclass(frozen=True)
class Card:
    """What a checkpoint is, written as `NAME.card.json` beside `NAME.zip` and read by every phase
    (agents.load_agent): the task and its view, the network, the world, and what it was trained from
    (a dataset or a run; None from scratch). Checkpoints older than the card carry the same inside
    the zip (`model.dronekt`), which is what load_agent reads where there is no card."""

    task: str
    view: str
    arch: str
    share_features: bool
    env_config: dict[str, Any]
    trained_from: str | list[str] | None = None

    @classmethod
    def read(cls, path: Path) -> Card:
        data = read_json(path)
        missing = [k for k in CARD_FIELDS[:5] if not isinstance(data, dict) or k not in data]
        if missing:
            raise RunError(f"{path}: a checkpoint card without {', '.join(missing)}")
        return cls(**{k: data.get(k) for k in CARD_FIELDS})


def card_path(zip_path: str | Path) -> Path:
    return Path(zip_path).with_suffix(".card.json")


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def write_json(path: str | Path, data: Any) -> None:
    """Written under a temporary name and renamed, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=str) + "\n")
    os.replace(tmp, path)


def read_json(path: str | Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except json.JSONDecodeError as err:
        raise RunError(f"{path}: not valid JSON ({err})") from None


def read_progress(path: str | Path) -> list[dict[str, Any]]:
    """A PPO run's progress.csv (train.PROGRESS_COLUMNS), its rows as numbers (None where empty)."""
    with open(path, newline="") as f:
        return [{k: None if v == "" else int(v) if k in ("iteration", "timesteps", "episodes") else float(v)
                 for k, v in row.items()} for row in csv.DictReader(f)]


CHECKPOINT = "checkpoint"  # the run folder's sub-folder that a killed PPO or Phase 2 run resumes from
RUN_FILES = ("config.json", "command.txt", "git_revision.txt")  # what marks a folder as a run's


def start_run(out: str | Path, config: dict[str, Any], overwrite: bool = False) -> Path:
    """Create a run folder with config.json, command.txt and the code revision. A folder that
    already holds something is refused, unless `overwrite` and it is a run folder: then it is
    cleared first, so that no file of the old run (a checkpoint, its logs) stays beside the new."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"{out}: a file, not a run folder; choose another --out")
    if out.is_dir() and any(out.iterdir()):
        if not any((out / name).is_file() for name in RUN_FILES):
            raise RunError(f"{out}: not empty and not a run folder; choose another --out (nothing was changed)")
        if not overwrite:
            raise RunError(f"{out}: holds another run; give --overwrite to replace it or choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", config)
    (out / "command.txt").write_text(" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) + "\n")
    (out / "git_revision.txt").write_text(git_revision() + "\n")
    return out


def resume_state(run_dir: Path, config: dict[str, Any], required: dict[str, type | tuple[type, ...]] | None = None
                 ) -> dict[str, Any] | None:
    """The state to resume `run_dir` from (its checkpoint/state.json: a PPO run's or a Phase 2 run's), or None
    where it has none (the run starts over). `required`: the fields it must have, with their types.
    Refuses a finished run, one made with other settings and a damaged state, so that nothing of it is lost."""
    recorded = run_dir / "config.json"
    if not recorded.is_file():
        return None
    if (run_dir / "summary.json").is_file():
        raise RunError(f"{run_dir}: the run has finished (summary.json); nothing to resume")
    if read_json(recorded) != json.loads(json.dumps(config, default=str)):
        raise RunError(f"{run_dir}: made with other settings than this command's (its config.json); "
                         "resume it with its own command (command.txt) or choose another --out")
    path = run_dir / CHECKPOINT / "state.json"
    if not path.is_file():
        return None
    state = read_json(path)
    bad = [k for k, kind in (required or {}).items() if not isinstance(state, dict) or k not in state
           or not isinstance(state[k], kind) or isinstance(state[k], bool)]  # no field of a state is a bool
    if not isinstance(state, dict) or bad:
        what = f"a JSON {type(state).__name__}" if not isinstance(state, dict) else f"no valid {', '.join(bad)}"
        raise RunError(f"{path}: not a checkpoint's state ({what}); the run cannot resume from it: run the "
                       "command again with --overwrite to start it over")
    return state


def open_run(out: str | Path, config: dict[str, Any], overwrite: bool = False, resume: bool = False,
             required: dict[str, type | tuple[type, ...]] | None = None) -> tuple[Path, dict[str, Any] | None]:
    """The run folder and, with `resume`, the state to go on from (resume_state); None where the run starts
    from nothing in a new folder (start_run), which replaces a run of these settings killed before its
    first checkpoint."""
    state = resume_state(Path(out), config, required) if resume else None
    if state is not None:
        return Path(out), state
    return start_run(out, config, overwrite=overwrite or (resume and Path(out, "config.json").is_file())), None
