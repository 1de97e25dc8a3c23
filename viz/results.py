"""The benchmark's numbers from its result files: means, spreads, reductions within same-machine pairs,
the rule's floor. The report's tables and figures are built from these."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import Any

from dronekt.pipeline.config import SENSORS, PPOConfig
from dronekt.pipeline.errors import GridError
from dronekt.pipeline.runinfo import machine_key

TRANSFER = ("proposed", "dagger")  # the paper's method; ours beyond it (relabel rounds, critic warm-up)


RULE_ITERATIONS = PPOConfig().patience  # the stopping rule: success >= 90 % in 5 consecutive iterations


TASK_NAMES = {"navigation": "navigation (the source's task: depth grid + target)",
              "search-depth": "target search, depth",
              "search-rgbd": "target search, RGB-D", "search-rgb": "target search, RGB"}


# The paper's numbers (Jang & Kim), for the columns beside ours.
PAPER = {
    "baseline_seconds": {"navigation": 3528, "search-depth": 108177, "search-rgbd": 68448, "search-rgb": 40766},
    "collect_seconds": {"depth": 68.54, "rgbd": 71.37, "rgb": 66.75},
    "pretrain_seconds": {"depth": 1750.67, "rgbd": 1581.59, "rgb": 1738.97},
    "finetune_seconds": {"depth": 20192.02, "rgbd": 1429.09, "rgb": 2244.08},
    "reduction": {"depth": 79.65, "rgbd": 94.29, "rgb": 88.04},
    "dataset_steps": {"depth": 21047, "rgbd": 20421, "rgb": 18596},
    "dataset_success": {"depth": 90, "rgbd": 90, "rgb": 91},
    "epochs": {"depth": 345, "rgbd": 315, "rgb": 361},
    "policy_loss": {"depth": 0.013, "rgbd": 0.010, "rgb": 0.012},
    "value_loss": {"depth": 0.025, "rgbd": 0.013, "rgb": 0.028},
    "pretrained_success": {"depth": 82.2, "rgbd": 76.8, "rgb": 62.6},
}


def load_results(results: str | Path) -> list[dict[str, Any]]:
    results = Path(results)
    if not results.is_dir():
        raise FileNotFoundError(f"{results}: no such folder of result files")
    out = []
    for path in sorted(results.glob("*.json")):
        try:
            r = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise GridError(f"{path}: not valid JSON ({err})") from None
        for key in ("task", "method", "seed", "converged", "timesteps", "wall_seconds"):
            if key not in r:
                raise GridError(f"{path}: result without {key!r}")
        r["_file"] = path.name
        out.append(r)
    return out


HELDOUT = "heldout"  # a results folder's records of its agents flown on held-out worlds (benchmark heldout)


def load_heldout(results: str | Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """The held-out records of a results folder by (method, task, seed); none where it has no such folder."""
    folder = Path(results) / HELDOUT
    out = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise GridError(f"{path}: not valid JSON ({err})") from None
        needed = {"method", "task", "seed", "episodes", "seed_base", "agents"}
        if not isinstance(record, dict) or not needed <= set(record):
            raise GridError(f"{path}: not a held-out record (method, task, seed, episodes, seed_base, agents)")
        out[record["method"], record["task"], record["seed"]] = record
    return out


def stats(values: list[float]) -> tuple[float, float] | None:
    """Mean and sample standard deviation (0 for one value); None for no values."""
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not values:
        return None
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def fmt(s: tuple[float, float] | None, digits: int = 0, pct: bool = False) -> str:
    if s is None:
        return "missing"
    scale = 100 if pct else 1
    return f"{s[0] * scale:,.{digits}f} ± {s[1] * scale:,.{digits}f}" + (" %" if pct else "")


def cell(runs: list[dict], key: str, digits: int = 0, pct: bool = False) -> str:
    """Mean ± spread over the converged runs, and a note of those that did not converge."""
    if not runs:
        return "missing"
    conv = [r for r in runs if r["converged"]]
    text = fmt(stats([r[key] for r in conv]), digits, pct) if conv else "—"
    failed = len(runs) - len(conv)
    if failed:
        text += f" ({failed} of {len(runs)} not converged)"
    return f"{text} (n={len(conv)})" if conv else text


def steal(r: dict) -> str:
    return "-" if r.get("cpu_steal") is None else f"{100 * r['cpu_steal']:.0f} %"


def reduction(base: list[dict], prop: list[dict], key: str) -> str:
    b = stats([r.get(key) for r in base if r["converged"]])
    p = stats([r.get(key) for r in prop if r["converged"]])
    if b is None or p is None:
        if not base or not prop:
            return "missing"
        if any(r.get(key) is None for r in base + prop if r["converged"]):
            return "not recorded"  # e.g. CPU seconds, in result files written before they were
        return "n/a (a method did not converge)"
    text = f"{100 * (1 - p[0] / b[0]):.2f} %"
    if any(not r["converged"] for r in base + prop):
        text += " (converged runs only)"
    return text


def pairs(base: list[dict], moved: list[dict], key: str, bounds: bool = False) -> tuple[list[tuple[dict, dict]],
                                                                                    list[str]]:
    """The (baseline, transfer) runs of one seed that a ratio of `key` seconds may compare: both met the
    rule (`bounds`: or the baseline ran to its budget, its seconds a lower bound), both recorded `key`, on
    one machine (runinfo.machine_key: the CPU, its speed flags, its cores) at one code revision. With them,
    why each other seed was left out (one short reason per seed)."""
    by_seed = {r["seed"]: r for r in base}
    kept, why = [], []
    for m in sorted(moved, key=lambda r: r["seed"]):
        b = by_seed.get(m["seed"])
        machines = machine_key((b or {}).get("machine")), machine_key(m.get("machine"))
        revisions = {(b or {}).get("git_revision"), m.get("git_revision"),
                     m.get("pretrain_git_revision", m.get("git_revision"))}
        if b is None:
            why.append("without a baseline")
        elif not ((b["converged"] or bounds) and m["converged"]):
            why.append("rule not met")
        elif b.get("machine", {}).get("cpu") != m.get("machine", {}).get("cpu") or (
                None not in machines and machines[0] != machines[1]):
            why.append("on other machines")
        elif None in machines:
            why.append("CPU flags not recorded")
        elif b.get(key) is None or m.get(key) is None:
            why.append(f"{key.split('_')[0]} seconds not recorded")
        elif len(revisions) > 1:
            why.append("other code revisions")
        else:
            kept.append((b, m))
    return kept, why


def paired_reduction(base: list[dict], moved: list[dict], key: str) -> str:
    """The reduction in `key` seconds over the pairs of one machine and one revision (`pairs`), with how
    many pairs it has; refused, with the reasons, where no seed makes a pair: seconds from two machines
    measure the machines as much as the methods."""
    if not base or not moved:
        return "missing"
    kept, why = pairs(base, moved, key)
    reasons = ", ".join(f"{why.count(w)} seed{'s' * (why.count(w) > 1)} {w}" for w in dict.fromkeys(why))
    if not kept:
        return f"refused: no same-machine pair ({reasons})"
    b, m = (statistics.fmean(r[key] for r in side) for side in zip(*kept))
    return f"{100 * (1 - m / b):.1f} % ({len(kept)} pair{'s' * (len(kept) > 1)}" + (
        f"; left out: {reasons})" if why else ")")


def when(rs: list[dict]) -> str:
    """When and on which CPU each method's runs finished, so that a reader sees whether times were measured
    back to back on one machine."""
    parts, cpus = [], set()
    for method in ("baseline", *TRANSFER):
        mine = [r for r in rs if r["method"] == method]
        dates = sorted(r["finished_utc"][:10] for r in mine if r.get("finished_utc"))
        missing = len(mine) - len(dates)
        if not mine:
            continue
        text = f"{method}: {len(mine)} runs"
        if dates:
            text += f", {len(dates)} finished {dates[0]}" + (f" to {dates[-1]}" if dates[-1] != dates[0] else "")
        if missing:
            text += f", {missing} from before dates were recorded"
        mine_cpus = sorted({r.get("machine", {}).get("cpu", "CPU not recorded") for r in mine})
        cpus.update(mine_cpus)
        parts.append(text + ", on " + " and ".join(mine_cpus))
    if not parts:
        return ""
    text = "Dates (UTC): " + "; ".join(parts) + ". Seconds compare best between runs made back to back on one machine."
    if len(cpus) > 1:
        text += (" These runs come from more than one kind of CPU, so a reduction in seconds between them is the "
                 "machines' difference as well as the methods'; env steps, iterations and success rates are not.")
    return text


PHASES = [("collect_seconds", "Phase 1: the source collects the dataset", "tab:green"),
          ("pretrain_seconds", "Phase 2: supervised pre-training (and relabel rounds)", "tab:purple"),
          ("finetune_seconds", "Phase 3: PPO fine-tuning", "tab:blue")]


def mean_seconds(runs, task: str) -> dict[str, Any]:
    """Mean wall seconds of the converged runs of a task: the baseline's total, each transfer method's
    per phase (PHASES); a method without a converged run is left out."""
    out: dict[str, Any] = {}
    base = [r["wall_seconds"] for r in runs("baseline", task) if r["converged"]]
    if base:
        out["baseline"] = statistics.fmean(base)
    for method in TRANSFER:
        done = [r for r in runs(method, task) if r["converged"]]
        if done:
            out[method] = [statistics.fmean(r[key] for r in done) for key, *_ in PHASES]
    return out


def cpus_of(rs: list[dict]) -> str:
    """The CPUs a cell's runs ran on, short ("Intel Xeon", "AMD EPYC")."""
    names = {(r.get("machine") or {}).get("cpu", "?").replace("(R)", "").replace(" Processor", "") for r in rs}
    return " + ".join(sorted(" ".join(n.split()) for n in names)) or "-"


SENSOR_NAMES = {"depth": "depth", "rgbd": "RGB-D", "rgb": "RGB"}


def mean_of(rs: list[dict], key: str, scale: float = 1.0, digits: int = 0) -> str:
    values = [r[key] for r in rs if r.get(key) is not None]
    return f"{scale * statistics.fmean(values):,.{digits}f}" if values else "-"


def grid_runs(rs: list[dict]):
    """runs(method, task): that cell's result files, by seed."""
    def runs(method: str, task: str) -> list[dict]:
        return sorted((r for r in rs if r["method"] == method and r["task"] == task), key=lambda r: r["seed"])
    return runs


def one_world(rs: list[dict], results: str | Path) -> str:
    """The world the result files share, in words; a ValueError if they come from several."""
    worlds: dict[str, list[str]] = {}
    for r in rs:
        if "env" in r:
            worlds.setdefault(json.dumps(r["env"], sort_keys=True), []).append(r["_file"])
    if len(worlds) > 1:
        groups = "; ".join(", ".join(files) for files in worlds.values())
        raise GridError(f"{results}: result files of {len(worlds)} different worlds (env configs): {groups}; "
                         "move the older ones to an archive folder")
    unrecorded = [r["_file"] for r in rs if "env" not in r]
    world = ", ".join(f"{k}={v}" for k, v in json.loads(next(iter(worlds))).items()) if worlds else "not recorded"
    if worlds and unrecorded:
        world += f" (not recorded in {', '.join(unrecorded)})"
    return world


def rule_floor(runs: list[dict]) -> tuple[float, float] | None:
    """(env steps per fine-tuning iteration, the rule's floor) of a transfer method's runs: the rule
    needs RULE_ITERATIONS of fine-tuning even from a perfect pre-trained agent, so no run of it can
    cost fewer steps than its dataset plus those rollouts. None without a run that records them."""
    timed = [r for r in runs if r.get("iterations")]
    if not timed:
        return None
    iteration = statistics.fmean(r["finetune_timesteps"] / r["iterations"] for r in timed)
    return iteration, statistics.fmean(r["dataset_steps"] for r in timed) + RULE_ITERATIONS * iteration


def transfer_method(task: str, runs) -> str:
    """The ladder's transfer method for a task: dagger where it ran, else the paper's where that ran;
    a task with neither yet takes its world's (dagger once any sensor of that world ran it)."""
    for method in ("dagger", "proposed"):
        if runs(method, task):
            return method
    return "dagger" if any(runs("dagger", t) for t in SENSORS.values()) else "proposed"
