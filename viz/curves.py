"""The paper's Figs. 2 and 3: success rate over training iterations, one line per run, EMA-smoothed."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from dronekt.pipeline import runinfo  # noqa: E402


def ema(values: list[float], alpha: float = 0.3) -> list[float]:
    """Exponentially weighted moving average; an iteration without episodes (NaN) keeps the last value."""
    out, last = [], None
    for v in values:
        if v == v:  # not NaN
            last = v if last is None else alpha * v + (1 - alpha) * last
        out.append(float("nan") if last is None else last)
    return out


def read_progress(run: str | Path) -> tuple[list[int], list[float]]:
    path = Path(run) / "progress.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (give run folders of train or finetune)")
    rows = runinfo.read_progress(path)
    return [r["iteration"] for r in rows], [r["success_rate"] for r in rows]


def label(run: str | Path) -> str:
    summary = Path(run) / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        return f"{s.get('task', Path(run).name)} seed {s.get('seed', '?')}"
    return Path(run).name


def _rule_of(run: str | Path) -> tuple[float | None, int | None]:
    """A run's stopping threshold (its config.json's) and the iteration where it met the rule (None: not met)."""
    config, summary = Path(run) / "config.json", Path(run) / "summary.json"
    threshold = json.loads(config.read_text()).get("ppo", {}).get("success_threshold") if config.is_file() else None
    s = json.loads(summary.read_text()) if summary.is_file() else {}
    return threshold, s.get("iterations") if s.get("converged") else None


def plot_curves(runs: list[str | Path], out: str | Path, title: str = "", threshold: float | None = None,
                alpha: float = 0.3):
    """Per run, its success rate per iteration (faint points), their EMA (a line) and where it met its stopping
    rule (a star); the threshold is the runs' own (their config.json's) unless given. Returns the figure."""
    out = Path(out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: no such folder for the figure")
    curves = [(label(r), *read_progress(r), *_rule_of(r)) for r in runs]
    thresholds = {t for *_, t, _ in curves if t is not None}
    threshold = threshold if threshold is not None else (thresholds.pop() if len(thresholds) == 1 else 0.9)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=150)
    for k, (name, iterations, rates, _, met) in enumerate(curves):
        color = f"C{k}"
        ax.plot(iterations, [100 * v for v in rates], ".", color=color, alpha=0.35, markersize=4)
        ax.plot(iterations, [100 * v for v in ema(rates, alpha)], color=color, label=f"{name} (EMA {alpha})",
                linewidth=1.5)
        if met is not None and met in iterations:
            ax.plot(met, 100 * rates[iterations.index(met)], "*", color=color, markersize=12, markeredgecolor="black",
                    label=f"rule met at iteration {met}")
    ax.axhline(100 * threshold, color="grey", linestyle="--", linewidth=1,
               label=f"stopping rule: {threshold:.0%} in 5 consecutive iterations (dots: each iteration)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("PPO iteration (4,096 env steps each by default)")
    ax.set_ylabel("success rate per iteration (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return fig
