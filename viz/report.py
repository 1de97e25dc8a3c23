"""reports/REPORT.md: the paper's Tables 1-6 and Figs. 2-3, a Fig. 4 of seconds, from reports/results/*.json,
a Fig. 5 of the saving against difficulty, from those and reports/ladder/LEVEL/*.json, and a Fig. 6 of
the hardest world's curves.

Nothing in the report is typed by hand: every figure comes from a result file, and a cell
without a finished run says so.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from dronekt.pipeline.config import LADDER, SENSORS, PPOConfig  # noqa: E402
from dronekt.pipeline.errors import GridError
from dronekt.pipeline.runinfo import machine_key
from dronekt.viz.curves import ema  # noqa: E402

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


def _rule_line(ax) -> None:
    ax.axhline(90, color="grey", linestyle="--", linewidth=1, label="90 %: the stopping rule's threshold")
    ax.set_ylim(-2, 102)


def fig2_baseline(runs, folder: Path) -> list[str]:
    """Fig. 2: PPO from scratch, success rate per iteration, one line per seed."""
    title = "Fig. 2: PPO from scratch (baseline)"
    present = [t for t in TASK_NAMES if runs("baseline", t)]
    if not present:
        return [f"## {title}", "", "missing: no result files yet", ""]
    fig, axes = plt.subplots(1, len(present), figsize=(3.6 * len(present), 3.3), dpi=150, squeeze=False)
    for ax, task in zip(axes[0], present):
        for r in runs("baseline", task):
            curve = r.get("curve") or []
            ax.plot([c[0] for c in curve], [100 * v for v in ema([c[2] for c in curve])], label=f"seed {r['seed']}")
        _rule_line(ax)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(TASK_NAMES[task], fontsize=9)
        ax.set_xlabel("PPO iteration (4,096 env steps)")
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("success rate per iteration (%), EMA 0.3")
    fig.tight_layout()
    fig.savefig(folder / "fig2_baseline.png")
    plt.close(fig)
    return [f"## {title}", "", f"![{title}](fig2_baseline.png)", ""]


def fig3_transfer(runs, folder: Path, title: str = "Fig. 3: from scratch against the transfer, in env steps",
                  name: str = "fig3_finetune.png") -> list[str]:
    """Fig. 3: baseline and transfer methods on one axis of env steps, the transfer runs' fine-tuning
    shifted right by their dataset, so that the gap between the curves is the saving. The ladder's
    hardest world gets the same figure (Fig. 6)."""
    present = [s for s in SENSORS if any(runs(m, SENSORS[s]) for m in TRANSFER)]
    if not present:
        return [f"## {title}", "", "missing: no result files yet", ""]
    fig, axes = plt.subplots(1, len(present), figsize=(4.4 * len(present), 4.0), dpi=150, squeeze=False)
    colors = {"baseline": "tab:grey", "proposed": "tab:blue", "dagger": "tab:orange"}
    labels = {"baseline": "PPO from scratch",
              "proposed": "transfer (the paper's): Phase 1 dataset, then Phase 3 (Phase 2 takes no env steps)",
              "dagger": "transfer with relabel rounds: dataset and the agent's own flights, then Phase 3"}
    # A log axis of env steps: the transfer's curves, a tenth of the baseline's length, get room of their own.
    # Each method's dataset is a bar of its own below the curves (the paper's, then dagger's), not one on another.
    start = 2.0  # thousands of env steps where the axis begins (the first PPO iteration is 4,096)
    for ax, sensor in zip(axes[0], present):
        task = SENSORS[sensor]
        for method in ("baseline", *TRANSFER):
            for k, r in enumerate(runs(method, task)):
                curve = r.get("curve") or []
                offset = r.get("dataset_steps", 0) if method != "baseline" else 0
                xs, ys = [(offset + c[1]) / 1000 for c in curve], [100 * v for v in ema([c[2] for c in curve])]
                ax.plot(xs, ys, color=colors[method], linewidth=1.2, label=None if k else labels[method])
                if curve and not r["converged"]:  # ran to its step budget without meeting the rule
                    ax.plot(xs[-1], ys[-1], marker="X", markersize=8, color=colors[method], markeredgecolor="black",
                            linestyle="none", label="ran to its budget: the rule not met")
                if method != "baseline":
                    y = -4 - 5 * TRANSFER.index(method)
                    ax.plot([start, offset / 1000], [y, y], color=colors[method], linewidth=3, solid_capstyle="butt",
                            label=None if k else f"{method}'s dataset (env steps before Phase 3)")
        _rule_line(ax)
        ax.set_xscale("log")
        ax.set_xlim(start, None)
        top = ax.get_xlim()[1]
        ticks = [t for t in (2, 5, 10, 20, 50, 100, 200, 500, 2000) if t <= top]
        ax.set_xticks(ticks, [f"{t:,}" for t in ticks])
        ax.minorticks_off()
        ax.set_ylim(-4 - 5 * len(TRANSFER), 100)
        ax.set_title(TASK_NAMES[task], fontsize=9)
        ax.set_xlabel("env steps (thousands, log)")
    axes[0][0].set_ylabel("success per iteration (%), EMA 0.3")
    handles = {label: h for ax in axes[0] for h, label in zip(*ax.get_legend_handles_labels())}
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))  # the legend below the panels, off the curves
    fig.savefig(folder / name)
    plt.close(fig)
    return [f"## {title}", "", "One line per seed. The transfer's curve starts after its dataset (the thick "
            "segment on the axis: the env steps of Phase 1 and of any relabel rounds); what it saves is the "
            "distance between the curves where each reaches the rule.", "", f"![{title}]({name})", ""]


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


def fig4_seconds(runs, folder: Path) -> list[str]:
    """Fig. 4: where the seconds go. Per sensor, the mean wall seconds of PPO from scratch against each
    transfer method's, stacked by phase, so that the time reduction the paper claims can be read off."""
    title = "Fig. 4: from scratch against the transfer, in seconds"
    present = [s for s in SENSORS if any(runs(m, SENSORS[s]) for m in TRANSFER)]
    if not present:
        return [f"## {title}", "", "missing: no result files yet", ""]
    fig, axes = plt.subplots(1, len(present), figsize=(4.2 * len(present), 3.6), dpi=150, squeeze=False)
    for ax, sensor in zip(axes[0], present):
        task = SENSORS[sensor]
        seconds = mean_seconds(runs, task)
        base = seconds.pop("baseline", None)
        # Each bar names the CPU its runs ran on; a reduction is written only over same-machine pairs.
        names = [f"PPO from\nscratch\n({_cpus(runs('baseline', task))})",
                 *(("the paper's\ntransfer" if m == "proposed" else "dagger\n(ours)") + f"\n({_cpus(runs(m, task))})"
                   for m in seconds)]
        if base:
            ax.bar(0, base, color="tab:grey", label="PPO from scratch")
            ax.text(0, base, f"{base:,.0f} s", ha="center", va="bottom", fontsize=7)
        for x, (method, phases) in enumerate(seconds.items(), start=1):
            bottom = 0.0
            for height, (_, label, color) in zip(phases, PHASES):
                ax.bar(x, height, bottom=bottom, color=color, label=label)
                bottom += height
            paired = paired_reduction(runs("baseline", task), runs(method, task), "wall_seconds")
            unpaired = paired.startswith(("refused", "missing"))
            note = f"{bottom:,.0f} s\n" + ("not paired" if unpaired else f"-{paired.split(' %')[0]} %")
            ax.text(x, bottom, note, ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.set_title(TASK_NAMES[task], fontsize=9)
        ax.margins(y=0.2)
    axes[0][0].set_ylabel("wall seconds, mean of converged seeds")
    handles = {label: h for ax in axes[0] for h, label in zip(*ax.get_legend_handles_labels())}
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(folder / "fig4_seconds.png")
    plt.close(fig)
    return [f"## {title}", "", "Mean wall seconds of the converged seeds, each transfer method stacked by phase; "
            "under each bar the CPU its runs ran on, above it its total and its reduction against PPO from scratch "
            "over same-machine pairs only (\"not paired\" where the two ran on other machines or revisions: "
            "Table 2 says why).", "", f"![{title}](fig4_seconds.png)", ""]


def _cpus(rs: list[dict]) -> str:
    """The CPUs a cell's runs ran on, short ("Intel Xeon", "AMD EPYC")."""
    names = {(r.get("machine") or {}).get("cpu", "?").replace("(R)", "").replace(" Processor", "") for r in rs}
    return " + ".join(sorted(" ".join(n.split()) for n in names)) or "-"


SENSOR_NAMES = {"depth": "depth", "rgbd": "RGB-D", "rgb": "RGB"}


def _mean(rs: list[dict], key: str, scale: float = 1.0, digits: int = 0) -> str:
    values = [r[key] for r in rs if r.get(key) is not None]
    return f"{scale * statistics.fmean(values):,.{digits}f}" if values else "-"


def summary_table(rs: list[dict]) -> list[str]:
    """The short results table that the README shows, from the result files alone (a test checks that the
    README's copy is this one): per sensor, PPO from scratch against each transfer method in env steps,
    zero-shot success and Phase 3 iterations, and the env steps and CPU seconds saved (seconds over
    same-machine pairs only, `paired_reduction`)."""
    runs = grid_runs(rs)
    methods = [m for m in TRANSFER if any(r["method"] == m for r in rs)]
    lines = ["| sensor | method | seeds | env steps | before RL (zero-shot) | Phase 3 iterations | env steps saved "
             "(the rule's floor) | CPU seconds saved |", "|---|---|---|---|---|---|---|---|"]
    for sensor, name in SENSOR_NAMES.items():
        base = runs("baseline", SENSORS[sensor])
        done = [r for r in base if r["converged"]]
        lines.append(f"| {name} | PPO from scratch | {len(base)} | {_mean(done, 'timesteps')} | - | "
                     f"{_mean(done, 'iterations', digits=1)} | - | - |")
        for m in methods:
            moved = [r for r in runs(m, SENSORS[sensor]) if r["converged"]]
            floored = rule_floor(moved)
            b = statistics.fmean(r["timesteps"] for r in done) if done else None
            saved = "-"
            if b and moved:
                saved = f"{100 * (1 - statistics.fmean(r['timesteps'] for r in moved) / b):.1f} %"
            if b and floored:
                saved += f" ({100 * (1 - floored[1] / b):.1f} %)"
            label = "the paper's method" if m == "proposed" else f"`{m}`"
            # The zero-shot figure is the policy that Phase 3 starts from, at its temperature.
            temps = "/".join(sorted({f"{r.get('pretrain_temperature', 1.0):g}" for r in moved})) or "-"
            lines.append(f"| {name} | {label} | {len(runs(m, SENSORS[sensor]))} | {_mean(moved, 'timesteps')} | "
                         f"{_mean(moved, 'pretrain_success_rate', 100, 1)} % (T = {temps}) | "
                         f"{_mean(moved, 'iterations', digits=1)} | {saved} | "
                         f"{paired_reduction(base, runs(m, SENSORS[sensor]), 'cpu_seconds')} |")
    return lines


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


def header(rs: list[dict], results: str | Path) -> list[str]:
    world = one_world(rs, results)  # one report, one world: others would average incomparable runs
    machines = sorted({f"{r['machine'].get('cpu')} ({r['machine'].get('cores')} cores)" for r in rs if "machine" in r})
    revisions = sorted({r.get("git_revision", "?")[:12] for r in rs})
    lines = ["# dronekt benchmark report", "",
             "Generated by `dronekt benchmark report` (`make report`) from the result files in "
             f"`{results}` ({len(rs)} files); the runs come from `dronekt benchmark run` (`make benchmark`). "
             "Mean ± sample standard deviation over seeds, of converged runs (the stopping rule: success rate "
             ">= 90 % in 5 consecutive PPO iterations); runs that hit their step budget are counted and shown "
             "as not converged, never dropped.", "",
             f"Machine: {', '.join(machines) or 'none'}. Code revisions: {', '.join(revisions) or 'none'}.", "",
             f"World (the resolved EnvConfig of the runs): {world}.", ""]
    return lines


def table1(runs) -> list[str]:
    """Table 1: PPO from scratch per task."""
    lines = ["## Table 1: training from scratch (baseline)", "",
              "Reproduce: `dronekt benchmark run --tasks navigation search-depth search-rgbd search-rgb`.", "",
              "| task | seeds | wall seconds | env steps | per seed: s (CPU steal) | paper (s, RTX 8000, 6 workers) |",
              "|---|---|---|---|---|---|"]
    for task, name in TASK_NAMES.items():
        b = runs("baseline", task)
        seeds = ", ".join(f"{r['seed']}{'' if r['converged'] else '*'}" for r in b) or "-"
        per_seed = ", ".join(f"s{r['seed']}: {r['wall_seconds']:,.0f} ({steal(r)})" for r in b) or "-"
        lines.append(f"| {name} | {seeds} | {cell(b, 'wall_seconds')} | {cell(b, 'timesteps')} | {per_seed} | "
                     f"{PAPER['baseline_seconds'][task]:,} |")
    lines += ["", "(* not converged within its step budget.) CPU steal: the share of the VM's CPU that the "
              "hypervisor gave to other guests while the run trained (- where not recorded); it slows "
              "a run and leaves its steps as they are, so compare seconds with it in mind.", ""]
    for r in runs("source", "navigation"):
        cpu = "" if r.get("cpu_seconds") is None else f", {r['cpu_seconds']:,.0f} CPU s"
        lines += [f"The source agent of the transfer cells: navigation, seed {r['seed']}, trained on past the rule "
                  f"until success >= {100 * r['success_threshold']:.0f} % held for {RULE_ITERATIONS} iterations "
                  f"(`dronekt.pipeline.config.SOURCE_SUCCESS_THRESHOLD`): {'' if r['converged'] else 'NOT met, '}"
                  f"{r['timesteps']:,} env steps, {r['iterations']} iterations, {r['wall_seconds']:,.0f} s{cpu}. "
                  "As in the paper, no transfer total counts it: the old task's agent is trained once, for every "
                  "target.", ""]
    return lines


def table2(rs, runs, transfer_rows) -> list[str]:
    """Table 2: the seconds and steps of each transfer method against the baseline."""
    lines = ["## Table 2: baseline against the proposed method (Phase 1 + 2 + 3)", "",
              "Reproduce: `dronekt benchmark run` (all cells).", "",
              "| sensor | baseline s | Phase 1 s | Phase 2 s | Phase 3 s | total s | reduction (time) | "
              "reduction (CPU s) | baseline steps | proposed steps (dataset + Phase 3) | reduction (steps) | "
              "paper reduction |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for sensor, name, p in transfer_rows:
        task = SENSORS[sensor]
        b = runs("baseline", task)
        lines.append(f"| {name} | {cell(b, 'wall_seconds')} | {cell(p, 'collect_seconds', 1)} | "
                     f"{cell(p, 'pretrain_seconds')} | {cell(p, 'finetune_seconds')} | {cell(p, 'wall_seconds')} | "
                     f"{paired_reduction(b, p, 'wall_seconds')} | {paired_reduction(b, p, 'cpu_seconds')} | "
                     f"{cell(b, 'timesteps')} | "
                     f"{cell(p, 'timesteps')} | {reduction(b, p, 'timesteps')} | {PAPER['reduction'][sensor]} % |")
    lines += ["", "Reductions in seconds compare only pairs: a seed's baseline and transfer cell run on one machine "
              "(the same CPU model, speed flags and cores) at one code revision, as `dronekt benchmark run` runs "
              "them, back to back; each says how many pairs its mean has, and a row without a pair is refused "
              "with the reason. Reduction (CPU s): the same over CPU seconds (user + system, every process of the "
              "run), which a slower or shared host changes far less than wall seconds. Env steps do not depend "
              "on the machine: their reduction takes every converged seed. " + when(rs), ""]
    dagger = [r for r in rs if r["method"] == "dagger"]
    if dagger:
        lines += ["Rows \"SENSOR, dagger\": the method beyond the paper (reports/lab/dagger.md, settings in "
                  "`dronekt.pipeline.config.DAGGER`, `dagger_pretrain` and `dagger_finetune`): the same dataset, "
                  "then relabel rounds (the agent flies, the source labels its states), the policy sharpened to a "
                  "temperature, and Phase 3's aids. Its steps count the rounds' flights, its Phase 2 seconds the "
                  "fit's, the rounds' flights and their fits, and Table 5 gives its agent after the last round. "
                  "Per sensor, as its result files record: " + dagger_settings(dagger) + ".", ""]
    return lines


def dagger_settings(dagger: list[dict]) -> str:
    """What each sensor's dagger cells did beyond the paper's three phases, from their result files."""
    out = []
    for sensor, task in SENSORS.items():
        rs = [r for r in dagger if r["task"] == task]
        if not rs:
            continue
        parts = {f"{len(r['rounds'])} round(s)" if r.get("rounds") else "no round" for r in rs}
        parts |= {f"critic warm-up {r['critic_warmup']}" for r in rs if r.get('critic_warmup')}
        parts |= {f"images shifted by up to {r['pretrain_shift']} px, its own round 0" for r in rs
                  if r.get("pretrain_shift")}
        parts |= {f"T = {r.get('pretrain_temperature', 1.0):g}" for r in rs}
        parts |= {f"T annealed to 1 over {r['anneal']} iterations" for r in rs if r.get("anneal")}
        out.append(f"{sensor}: {', '.join(sorted(parts))}")
    return "; ".join(out)


def rule_floor(runs: list[dict]) -> tuple[float, float] | None:
    """(env steps per fine-tuning iteration, the rule's floor) of a transfer method's runs: the rule
    needs RULE_ITERATIONS of fine-tuning even from a perfect pre-trained agent, so no run of it can
    cost fewer steps than its dataset plus those rollouts. None without a run that records them."""
    timed = [r for r in runs if r.get("iterations")]
    if not timed:
        return None
    iteration = statistics.fmean(r["finetune_timesteps"] / r["iterations"] for r in timed)
    return iteration, statistics.fmean(r["dataset_steps"] for r in timed) + RULE_ITERATIONS * iteration


def floor_table(runs, transfer_rows) -> list[str]:
    """The stopping rule's floor: the most a transfer can save in steps."""
    lines = ["The stopping rule's floor: even a pre-trained agent that meets the rule at once fine-tunes for "
              f"{RULE_ITERATIONS} iterations, so the proposed method costs at least its dataset plus "
              f"{RULE_ITERATIONS} rollouts; that caps its possible reduction in steps against the baseline.", "",
              f"| sensor | iteration (env steps) | floor: dataset + {RULE_ITERATIONS} iterations | "
              "most reduction possible (steps) | measured |", "|---|---|---|---|---|"]
    for sensor, name, prop in transfer_rows:
        base = runs("baseline", SENSORS[sensor])
        floored = rule_floor(prop)
        if floored is None:
            lines.append(f"| {name} | missing | missing | missing | missing |")
            continue
        b = stats([r["timesteps"] for r in base if r["converged"]])
        iteration, floor = floored
        most = f"{100 * (1 - floor / b[0]):.2f} %" if b else "missing (no converged baseline)"
        lines.append(f"| {name} | {iteration:,.0f} | {floor:,.0f} | {most} | {reduction(base, prop, 'timesteps')} |")
    lines += [""]
    return lines


def table3(runs) -> list[str]:
    """Table 3: the Phase 1 datasets."""
    lines = ["## Table 3: Phase 1 datasets", "", "One dataset per seed serves all three sensors.", "",
              "| sensor | samples (steps) | success rate | collection s | paper samples / success / s |",
              "|---|---|---|---|---|"]
    for sensor in SENSORS:
        p = runs("proposed", SENSORS[sensor])
        lines.append(f"| {sensor} | {fmt(stats([r['dataset_steps'] for r in p]))} | "
                     f"{fmt(stats([r['dataset_success_rate'] for r in p]), 1, pct=True)} | "
                     f"{fmt(stats([r['collect_seconds'] for r in p]), 1)} | {PAPER['dataset_steps'][sensor]:,} / "
                     f"{PAPER['dataset_success'][sensor]} % / {PAPER['collect_seconds'][sensor]} |")
    lines += [""]
    return lines


def table4(runs) -> list[str]:
    """Table 4: Phase 2, pre-training."""
    lines = ["## Table 4: Phase 2 pre-training", "",
              "| sensor | epochs | seconds | CPU seconds | per seed: s per epoch, learning rate (code revision) | "
              "policy loss (eq. 2) | value loss (eq. 3) | paper epochs / s / L_pi / L_v |",
              "|---|---|---|---|---|---|---|---|"]
    for sensor in SENSORS:
        p = runs("proposed", SENSORS[sensor])
        # Seconds per epoch compare Phase 2's speed across runs that stopped at different epochs;
        # the revision shows which code pre-trained (a resumed grid mixes them).
        per = ", ".join(f"s{r['seed']}: {r['pretrain_seconds'] / r['pretrain_epochs']:.1f}, "
                        f"{r.get('pretrain_lr_schedule', 'constant')} "
                        f"({r.get('pretrain_git_revision', '?')[:7]})" for r in p) or "missing"
        lines.append(f"| {sensor} | {fmt(stats([r['pretrain_epochs'] for r in p]))} | "
                     f"{fmt(stats([r['pretrain_seconds'] for r in p]))} | "
                     f"{fmt(stats([r.get('pretrain_cpu_seconds') for r in p]))} | {per} | "
                     f"{fmt(stats([r['pretrain_policy_loss'] for r in p]), 3)} | "
                     f"{fmt(stats([r['pretrain_value_loss'] for r in p]), 3)} | {PAPER['epochs'][sensor]} / "
                     f"{PAPER['pretrain_seconds'][sensor]} / {PAPER['policy_loss'][sensor]} / "
                     f"{PAPER['value_loss'][sensor]} |")
    lines += ["", "Losses are on the validation episodes; our policy loss sums the squared error over the 5 "
              "logits (eq. 2's squared norm). Learning rate: constant is the paper's Adam at 5e-4; cosine warms "
              "up and anneals to 0 (`dronekt pretrain --lr-schedule`). Seconds exclude the 100 evaluation "
              "episodes.", ""]
    return lines


def table5(transfer_rows) -> list[str]:
    """Table 5: the pre-trained agents' success before any RL."""
    lines = ["## Table 5: success rate of the pre-trained agent (100 episodes, before any RL)", "",
              "| sensor | per seed | mean ± sd | paper mean |", "|---|---|---|---|"]
    for sensor, name, p in transfer_rows:
        per = ", ".join(f"s{r['seed']}: {100 * r['pretrain_success_rate']:.0f} %" for r in p) or "missing"
        lines.append(f"| {name} | {per} | {fmt(stats([r['pretrain_success_rate'] for r in p]), 1, pct=True)} | "
                     f"{PAPER['pretrained_success'][sensor]} % |")
    lines += [""]
    return lines


def table6(transfer_rows) -> list[str]:
    """Table 6: Phase 3, fine-tuning."""
    lines = ["## Table 6: Phase 3 fine-tuning", "",
              "| sensor | per seed: s (CPU steal) | mean s | mean env steps | paper mean s |", "|---|---|---|---|---|"]
    for sensor, name, p in transfer_rows:
        per = ", ".join(f"s{r['seed']}: {r['finetune_seconds']:,.0f}{'' if r['converged'] else '*'} ({steal(r)})"
                        for r in p)
        lines.append(f"| {name} | {per or 'missing'} | {cell(p, 'finetune_seconds')} | "
                     f"{cell(p, 'finetune_timesteps')} | {PAPER['finetune_seconds'][sensor]:,} |")
    lines += [""]
    return lines


def transfer_method(task: str, runs) -> str:
    """The ladder's transfer method for a task: dagger where it ran, else the paper's where that ran;
    a task with neither yet takes its world's (dagger once any sensor of that world ran it)."""
    for method in ("dagger", "proposed"):
        if runs(method, task):
            return method
    return "dagger" if any(runs("dagger", t) for t in SENSORS.values()) else "proposed"


def ladder_point(level: str, sensor: str, runs) -> dict[str, Any] | None:
    """What the best transfer method (dagger where it ran, else the paper's) saves against PPO from
    scratch for one sensor of one world, or None without both or where a transfer seed ran to its
    budget without meeting the rule (its mean would then flatter it: ladder_gap gives that row). A
    baseline that never met the rule within its budget gives a lower bound (`bound`): its steps and
    seconds are the least it would take, so a mean over seeds of which any ran to its budget is a bound
    too."""
    task = SENSORS[sensor]
    base = runs("baseline", task)
    method = transfer_method(task, runs)
    moved = runs(method, task)
    if not base or not moved or not all(r["converged"] for r in moved):
        return None
    bound = not all(r["converged"] for r in base)
    steps = statistics.fmean(r["timesteps"] for r in base)
    # Seconds over the pairs of one machine and revision only: CPU seconds where they were recorded (a
    # shared host changes them less), else wall seconds; None (no saving drawn) without a pair.
    kind = "cpu_seconds"  # a shared host moves wall seconds far more
    kept = pairs(base, moved, kind, bounds=True)[0]
    saved = (1 - statistics.fmean(m[kind] for _, m in kept) / statistics.fmean(b[kind] for b, _ in kept)
             if kept else None)
    floored = rule_floor(moved)
    floor = floored[1] if floored else None
    return {"level": level, "sensor": sensor, "method": method, "bound": bound, "baseline_steps": steps,
            "seeds": (len(base), len(moved)), "steps": statistics.fmean(r["timesteps"] for r in moved),
            "steps_saved": 1 - statistics.fmean(r["timesteps"] for r in moved) / steps,
            "seconds_saved": saved, "seconds_pairs": len(kept),
            "seconds_kind": "CPU" if kind == "cpu_seconds" else "wall",
            "floor": floor, "floor_saved": None if floor is None else 1 - floor / steps}


def ladder_gap(level: str, sensor: str, runs) -> str | None:
    """The table row of a world's sensor that ladder_point gives no saving for: which side has no result
    yet, or in how many seeds it ran to its budget without meeting the rule; None where nothing ran."""
    task = SENSORS[sensor]
    method = transfer_method(task, runs)
    base, moved = runs("baseline", task), runs(method, task)
    if not (base or moved):
        return None

    def side(rs: list[dict]) -> str:
        # Every seed counts, as in ladder_point: one that ran to its budget counts at it.
        if not rs:
            return "no result yet"
        mean, met = statistics.fmean(r["timesteps"] for r in rs), sum(r["converged"] for r in rs)
        if met == len(rs):
            return f"{mean:,.0f}"
        if not met:
            return f"not met in {mean:,.0f}"
        return f"\u2265 {mean:,.0f} (not met in {len(rs) - met} of {len(rs)} seeds)"

    return f"| {level} | {sensor} | {len(base)}, {len(moved)} | {side(base)} | {method} | {side(moved)} | - | - | - |"


def ladder_section(levels: dict[str, list[dict]], folder: Path) -> list[str]:
    """Saving against difficulty: one point per world of the ladder and sensor, the x axis the
    baseline's env steps, with the stopping rule's floor as a curve (the most a transfer can save)."""
    title = "Fig. 5: saving against difficulty (the ladder of worlds)"
    points, gaps = [], []
    for level, rs in levels.items():
        runs = grid_runs(rs)
        for sensor in SENSORS:
            if p := ladder_point(level, sensor, runs):
                points.append(p)
            elif row := ladder_gap(level, sensor, runs):
                gaps.append(row)
    lines = [f"## {title}", "", "Reproduce: `dronekt benchmark run --config LEVEL --results reports/ladder/LEVEL "
             "--runs runs/ladder/LEVEL --methods baseline dagger` (the default world's cells are the tables "
             "above). Per world and sensor: what the transfer (dagger where it ran, else the paper's) saves "
             "against PPO from scratch: the mean of every transfer seed against the mean of every baseline seed. "
             "\u2265: a baseline seed did not meet the rule within its budget and counts at it, "
             "so the saving is a lower bound. The floor: the most any transfer can save "
             "(its dataset plus 5 fine-tuning iterations). A row of dashes has no saving to give: one side "
             "has no result yet, or a transfer seed ran to its budget without meeting the rule.", "",
             "| world | sensor | seeds (baseline, transfer) | baseline env steps | method | transfer env steps | "
             "steps saved | CPU seconds saved (same-machine pairs) | the floor's saving |",
             "|---|---|---|---|---|---|---|---|---|"]
    if not points:
        return lines + (gaps or ["| missing | | | | | | | | |"]) + [""]
    for p in points:
        ge = "\u2265 " if p["bound"] else ""
        lines.append(f"| {p['level']} | {p['sensor']} | {p['seeds'][0]}, {p['seeds'][1]} | "
                     f"{ge}{p['baseline_steps']:,.0f} | {p['method']} | {p['steps']:,.0f} | "
                     f"{ge}{100 * p['steps_saved']:.1f} % | " + (
                         "refused: no same-machine pair | " if p["seconds_saved"] is None else
                         f"{ge}{100 * p['seconds_saved']:.1f} % ({p['seconds_pairs']} pair"
                         f"{'s' * (p['seconds_pairs'] > 1)}) | ")
                     + ("missing |" if p["floor"] is None else f"{100 * p['floor_saved']:.1f} % |"))
    lines += gaps
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), dpi=150)
    colors = {"depth": "tab:blue", "rgbd": "tab:purple", "rgb": "tab:red"}
    shapes = dict(zip(levels, "osD^v"))
    ticks = [50, 100, 200, 500, 1000, 2000, 5000]  # thousands of env steps: from world 3 up to the paper's
    low, high = min(ticks[0], min(p["baseline_steps"] for p in points) / 1500), 3000
    grid = [1000 * low * (high / low) ** (k / 50) for k in range(51)]
    floors = [p["floor"] for p in points if p["floor"] is not None]
    floor = statistics.fmean(floors) if floors else None
    for ax, key, name in ((axes[0], "steps_saved", "env steps saved (%)"),
                          (axes[1], "seconds_saved", "CPU seconds saved (%), same-machine pairs")):
        if key == "steps_saved" and floor is not None:
            ax.plot([x / 1000 for x in grid], [100 * max(0.0, 1 - floor / x) for x in grid], color="grey",
                    linestyle="--", linewidth=1, label=f"the floor: {floor:,.0f} steps (mean)")
        drawn = 0
        for p in points:
            if p[key] is None:  # no same-machine pair: no seconds to draw
                continue
            # The three sensors of a world sit a little apart, so that their markers do not hide each other.
            x = p["baseline_steps"] / 1000 * (0.93, 1.0, 1.07)[list(colors).index(p["sensor"])]
            ax.scatter(x, 100 * p[key], marker=shapes[p["level"]], s=40, facecolors=colors[p["sensor"]],
                       edgecolors="black", linewidths=0.4, label=f"{p['level']}, {p['sensor']}")
            drawn += 1
            if p["bound"]:  # a lower bound: the true point lies up and to the right
                ax.annotate("", xy=(x * 1.4, 100 * p[key] + 4), xytext=(x, 100 * p[key]),
                            arrowprops=dict(arrowstyle="->", color=colors[p["sensor"]]))
        goal = 95 if key == "steps_saved" else 80
        ax.axhline(goal, color="black", linewidth=0.6, linestyle=":", label=f"{goal} %: the goal")
        if not drawn:
            ax.text(0.5, 0.5, "no same-machine pairs yet:\nseconds saved are drawn only between\nruns of one "
                    "machine at one revision", transform=ax.transAxes, ha="center", va="center", fontsize=8)
        ax.set_xscale("log")
        ax.set_xlim(0.9 * low, high)  # both panels alike, with room for a bound's arrow
        ax.set_xticks([t for t in ticks if low <= t <= high], [f"{t:,}" for t in ticks if low <= t <= high])
        ax.minorticks_off()
        ax.set_xlabel("PPO from scratch: env steps to the rule (thousands, log)")
        ax.set_ylabel(name)
        ax.set_ylim(0, 100)
    for ax in axes:
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_title("env steps; arrows: lower bounds (a baseline ran out of budget)", fontsize=9)
    axes[1].set_title("CPU seconds", fontsize=9)
    fig.tight_layout()
    fig.savefig(folder / "fig5_ladder.png")
    plt.close(fig)
    return lines + ["", f"![{title}](fig5_ladder.png)", ""]


def load_ladder(default: list[dict], ladder: str | Path) -> dict[str, list[dict]]:
    """The ladder's result files by world: the default world's (already loaded), each other level's from
    `ladder/LEVEL/`, easiest first (config.LADDER); each folder must hold one world."""
    levels = {"default": default}
    for level in LADDER[1:]:
        if (Path(ladder) / level).is_dir():
            levels[level] = load_results(Path(ladder) / level)
            one_world(levels[level], Path(ladder) / level)
    return levels


def build_report(results: str | Path = "reports/results", out: str | Path = "reports/REPORT.md",
                 ladder: str | Path | None = None) -> Path:
    """The report of the grid in `results`, and the ladder of worlds from `ladder` (by default the
    folder `ladder` beside `results`)."""
    rs = load_results(results)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = grid_runs(rs)
    shown = [m for m in TRANSFER if any(r["method"] == m for r in rs)] or ["proposed"]
    # (sensor, row label, that method's runs): "depth" is the paper's method, "depth, dagger" ours.
    transfer_rows = [(sensor, sensor if m == "proposed" else f"{sensor}, {m}", runs(m, SENSORS[sensor]))
                     for sensor in SENSORS for m in shown]
    levels = load_ladder(rs, ladder or Path(results).parent / "ladder")
    lines = (header(rs, results) + ["## In short (the README's table)", ""] + summary_table(rs) + [""]
             + table1(runs) + table2(rs, runs, transfer_rows) + floor_table(runs, transfer_rows)
             + table3(runs) + table4(runs) + table5(transfer_rows) + table6(transfer_rows)
             + fig2_baseline(runs, out.parent) + fig3_transfer(runs, out.parent) + fig4_seconds(runs, out.parent)
             + ladder_section(levels, out.parent))
    if (top := list(levels)[-1]) != "default":  # the curves behind the ladder's hardest point
        lines += fig3_transfer(grid_runs(levels[top]), out.parent, name="fig6_ladder_curves.png",
                               title=f"Fig. 6: world `{top}`, the top of the ladder: from scratch against the "
                                     "transfer, in env steps")
    out.write_text("\n".join(lines) + "\n")
    return out


def load_budget(results: str | Path) -> list[dict[str, Any]]:
    """The Phase 2 trade study's cells: every result file under `results`/e*/ (`benchmark run --phase2-epochs N
    --results results/eN`), each with its budget."""
    cells = []
    for folder in sorted(Path(results).glob("e*")):
        for r in load_results(folder):
            if r["method"] != "source":
                cells.append({**r, "budget": r.get("pretrain_schedule_epochs") or int(folder.name[1:])})
    return cells


def budget_figure(results: str | Path, out: str | Path) -> list[str]:
    """The Phase 2 trade figure: per sensor, the total CPU seconds of Phase 1 + 2 + 3 (stacked) and the
    zero-shot success against Phase 2's budget of epochs; a cell whose Phase 3 did not meet the rule within
    its step cap is drawn hatched, its seconds a lower bound. With it, the table of the cells."""
    cells = load_budget(results)
    if not cells:
        raise GridError(f"{results}: no result files under e*/ (run `dronekt benchmark run --phase2-epochs N "
                        f"--results {results}/eN` first)")
    sensors = [s for s in SENSORS if any(c["task"] == SENSORS[s] for c in cells)]
    fig, axes = plt.subplots(1, len(sensors), figsize=(4.2 * len(sensors), 3.8), dpi=150, squeeze=False)
    lines = ["| sensor | Phase 2 epochs | before RL | Phase 3 iterations | env steps | CPU s: Phase 1 / 2 / 3 | "
             "CPU s total | wall s total | machine |", "|---|---|---|---|---|---|---|---|---|"]
    for ax, sensor in zip(axes[0], sensors):
        mine = sorted((c for c in cells if c["task"] == SENSORS[sensor]), key=lambda c: c["budget"])
        x = list(range(len(mine)))
        bottom = [0.0] * len(mine)
        for (_, label, color), cpu_key in zip(PHASES, ("collect_cpu_seconds", "pretrain_cpu_seconds",
                                                         "finetune_cpu_seconds")):
            heights = [c.get(cpu_key) or 0.0 for c in mine]
            ax.bar(x, heights, bottom=bottom, color=color, label=label.split(":")[0],
                   hatch=None, edgecolor="white")
            bottom = [b + h for b, h in zip(bottom, heights)]
        for xi, c, top in zip(x, mine, bottom):
            ax.text(xi, top, ("" if c["converged"] else "\u2265 ") + f"{top:,.0f}", ha="center", va="bottom",
                    fontsize=8)
            if not c["converged"]:  # ran to its step cap: the seconds are a lower bound
                ax.bar([xi], [top], fill=False, hatch="//", edgecolor="black", linewidth=0)
        ax.set_xticks(x, [str(c["budget"]) for c in mine])
        ax.set_xlabel("Phase 2 budget (epochs of the fit)")
        ax.set_ylabel("CPU seconds, Phase 1 + 2 + 3")
        ax.set_title(f"{SENSOR_NAMES[sensor]}, seed {mine[0]['seed']}", fontsize=10)
        ax.set_ylim(0, max(bottom) * 1.25)
        twin = ax.twinx()
        twin.plot(x, [100 * c["pretrain_success_rate"] for c in mine], "ko-", label="before RL (zero-shot)")
        twin.set_ylim(0, 100)
        twin.set_ylabel("success before RL (%)")
        if ax is axes[0][0]:
            handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
            ax.legend(handles, [h.get_label() for h in handles], fontsize=7, loc="upper left")
        for c in mine:
            phases = " / ".join(f"{c.get(k) or 0:,.0f}" for k in ("collect_cpu_seconds", "pretrain_cpu_seconds",
                                                                  "finetune_cpu_seconds"))
            ge = "" if c["converged"] else "\u2265 "
            lines.append(f"| {SENSOR_NAMES[sensor]} | {c['budget']} | {100 * c['pretrain_success_rate']:.0f} % | "
                         f"{c['iterations']}{'' if c['converged'] else ' (rule not met)'} | {c['timesteps']:,} | "
                         f"{phases} | {ge}{c['cpu_seconds'] or 0:,.0f} | {ge}{c['wall_seconds']:,.0f} | "
                         f"{machine_key(c.get('machine')) or '?'} |")
    fig.suptitle("Phase 2's budget against the transfer's seconds (dagger; hatched: the rule not met in its cap)",
                 fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return lines
