"""What the grid reads from a finished run folder into its result file (its curve, world, code revision and
finishing time), and the check that a run folder it would reuse ran under the grid's settings."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from dronekt.pipeline.errors import GridError
from dronekt.pipeline.runinfo import read_json, read_progress


def finished_utc(run_dir: Path) -> str:
    """When a run finished (its summary's time): the report says which runs were timed back to back."""
    mtime = (run_dir / "summary.json").stat().st_mtime
    return datetime.fromtimestamp(mtime, timezone.utc).isoformat(timespec="seconds")


def curve_of(run_dir: Path) -> list[list[float]]:
    return [[r["iteration"], r["timesteps"], r["success_rate"]] for r in read_progress(run_dir / "progress.csv")]


def world_of(run_dir: Path) -> dict:
    """The resolved world a run flew in (config.json's env), so that a result file says it itself."""
    return read_json(run_dir / "config.json")["env"]


def revision_of(run_dir: Path) -> str:
    """The code a run ran, as its folder recorded it (a resumed grid mixes revisions)."""
    return (run_dir / "git_revision.txt").read_text().strip()


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"ppo": {"max_steps": 5}} -> {"ppo.max_steps": 5}."""
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


# Settings added after runs were recorded, with the value that behaves as the code before them did.
ADDED_LATER: dict[str, Any] = {"gap_labels": "source", "shift": 0, "depth_aux": 0.0, "round_beta": 0.0,
                               "round_beta_decay": 1.0}


def check_settings(run_dir: Path, expected: dict[str, Any]) -> None:
    """A finished run folder is reused only if its config.json has the settings this grid asks for:
    a default changed since (e.g. Phase 2's min_delta) would otherwise mix two settings in one table."""
    recorded = {**ADDED_LATER, **_flat(read_json(run_dir / "config.json"))}
    expected = json.loads(json.dumps(expected))  # as config.json holds it: tuples become lists
    diff = [f"{k} {recorded.get(k, 'not recorded')!r} (grid: {v!r})" for k, v in _flat(expected).items()
            if k not in recorded or recorded[k] != v]
    if diff:
        raise GridError(f"{run_dir}: finished under other settings than this grid's: {', '.join(diff)}; "
                         "move the folder away to run it again")
