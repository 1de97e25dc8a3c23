"""The repository stays light: no tracked file over 5 MB, nothing under runs/ (checkpoints and run
folders stay on the machine that made them)."""

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LIMIT = 5 * 1024 * 1024


def _tracked() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in out.stdout.decode().split("\0") if name]


def test_no_tracked_file_is_over_5_mb():
    big = [(name, (ROOT / name).stat().st_size) for name in _tracked()
           if (ROOT / name).is_file() and (ROOT / name).stat().st_size > LIMIT]
    assert not big, f"tracked files over 5 MB (keep them out of git): {big}"


def test_no_run_folder_or_checkpoint_is_tracked():
    tracked = _tracked()
    assert not [n for n in tracked if n.startswith("runs/")]
    assert not [n for n in tracked if n.endswith((".zip", ".ckpt", ".mcap", ".rrd"))]


def test_every_relative_link_in_the_docs_resolves():
    import re

    broken = []
    for name in _tracked():
        if not name.endswith(".md"):
            continue
        page = ROOT / name
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if not target.startswith(("http:", "https:", "mailto:")) and not (page.parent / target).exists():
                broken.append(f"{name}: {target}")
    assert not broken, broken


def test_no_page_refers_to_tracker_items():
    import re

    pattern = re.compile(r"\bissue #?\d+|\bthe issue's\b", re.IGNORECASE)
    hits = [name for name in _tracked() if name.endswith((".md", ".py")) and name != "tests/test_repository.py"
            and pattern.search((ROOT / name).read_text())]
    assert not hits, hits


def test_the_import_layers_hold():
    # pyproject.toml's [tool.importlinter]: no module imports from a layer above its own, so no circle.
    import shutil
    import sys

    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if lint is None:
        pytest.skip("import-linter is not installed (the dev extra)")
    out = subprocess.run([lint], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:]
