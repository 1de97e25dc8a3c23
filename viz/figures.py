"""The report's figures (PNG, 150 dpi): the baselines' curves, from scratch against the transfer, where
the seconds go, and the Phase 2 budget study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from dronekt.pipeline.config import SENSORS  # noqa: E402
from dronekt.pipeline.errors import GridError
from dronekt.pipeline.runinfo import machine_key
from dronekt.viz.curves import ema  # noqa: E402
from dronekt.viz.results import (
    PHASES,
    SENSOR_NAMES,
    TASK_NAMES,
    TRANSFER,
    cpus_of,
    load_results,
    mean_seconds,
    paired_reduction,
)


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
    # below the panels (the saved picture grows to hold it); one column under a single panel
    fig.tight_layout()
    fig.legend(handles.values(), handles.keys(), loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=min(2, len(present)), fontsize=8, frameon=False)
    fig.savefig(folder / name, bbox_inches="tight")  # the legend inside the picture, however many panels
    plt.close(fig)
    return [f"## {title}", "", "One line per seed. The transfer's curve starts after its dataset (the thick "
            "segment on the axis: the env steps of Phase 1 and of any relabel rounds); what it saves is the "
            "distance between the curves where each reaches the rule.", "", f"![{title}]({name})", ""]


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
        names = [f"PPO from\nscratch\n({cpus_of(runs('baseline', task))})",
                 *(("the paper's\ntransfer" if m == "proposed" else "dagger\n(ours)") + f"\n({cpus_of(runs(m, task))})"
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
    # below the panels (the saved picture grows to hold it); one column under a single panel
    fig.tight_layout()
    fig.legend(handles.values(), handles.keys(), loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=min(2, len(present)), fontsize=8, frameon=False)
    fig.savefig(folder / "fig4_seconds.png", bbox_inches="tight")
    plt.close(fig)
    return [f"## {title}", "", "Mean wall seconds of the converged seeds, each transfer method stacked by phase; "
            "under each bar the CPU its runs ran on, above it its total and its reduction against PPO from scratch "
            "over same-machine pairs only (\"not paired\" where the two ran on other machines or revisions: "
            "Table 2 says why).", "", f"![{title}](fig4_seconds.png)", ""]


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
