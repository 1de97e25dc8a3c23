"""The dataset's format on disk: its MCAP topics and frames, and its manifest (written last, checked field
by field on every read, so that a damaged or hand-edited one is refused with one line naming it)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from dronekt.pipeline.checks import is_number
from dronekt.pipeline.errors import DatasetError
from dronekt.pipeline.runinfo import read_json, write_json
from dronekt.pipeline.sim.views import IMAGE_VIEWS

ACTIONS = 5  # the discrete actions (env.ACTION_NAMES; not imported: env imports the simulator)


FORMAT_VERSION = 1


MANIFEST = "manifest.json"


LOCK = ".lock"  # held (an OS file lock) while a collection writes the folder


SHARD_KEYS = ("file", "sha256", "bytes", "messages", "episodes")


EPISODE_KEYS = ("index", "shard", "seed", "length", "return", "success", "start_ns", "end_ns")


# Topics (one place for every name).
TOPIC_STEP = "/step"


TOPIC_RGB = "/camera/rgb"


TOPIC_DEPTH = "/camera/depth"


TOPIC_CALIBRATION = "/camera/calibration"


TOPIC_TF = "/tf"


FRAME_WORLD = "world"


FRAME_DRONE = "drone"


FRAME_CAMERA = "camera"


METADATA_NAME = "dronekt"


def collected(root: str | Path) -> bool:
    """Whether `root` holds a dataset whose collection finished (its manifest says "complete")."""
    path = Path(root) / MANIFEST
    return path.is_file() and bool(read_json(path).get("complete"))


def write_manifest(root: Path, description: dict[str, Any], shards: list[dict], episodes: list[dict],
                   complete: bool) -> dict[str, Any]:
    episodes = sorted(episodes, key=lambda e: e["index"])
    steps = sum(e["length"] for e in episodes)
    manifest = {
        "format_version": FORMAT_VERSION, **description, "complete": complete,
        "counts": {"episodes": len(episodes), "steps": steps, "shards": len(shards),
                   "successes": sum(bool(e["success"]) for e in episodes)},
        "success_rate": (sum(bool(e["success"]) for e in episodes) / len(episodes)) if episodes else None,
        "bytes": sum(s["bytes"] for s in shards),
        "shards": sorted(shards, key=lambda s: s["file"]),
        "episodes": episodes,
    }
    write_json(root / MANIFEST, manifest)
    return manifest


KINDS = ("collect", "relabel", "eval")  # who flew: the source, a target agent the source labels, an evaluation


MAX_COUNT = 2**31 - 1  # beyond any real dataset: a count above it is a damaged or hand-edited manifest


def _is_int(v: Any, low: int = 0, high: int = MAX_COUNT) -> bool:
    return is_number(v) and isinstance(v, int) and low <= v <= high


def _is_num(v: Any) -> bool:
    return is_number(v) and math.isfinite(v)


def check_manifest(m: dict[str, Any], path: Path) -> None:
    """Every field of a manifest that dronekt reads, of the type and range datasets/README.md gives, and
    its counts those of its lists: a DatasetError naming the first field that is not."""
    def bad(field: str, what: str) -> DatasetError:
        return DatasetError(f"{path}: {field} is {short_repr(m_get(field))}, {what}")

    def m_get(field: str) -> Any:
        value: Any = m
        for part in field.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        return value

    version = m.get("format_version")
    if not _is_int(version) or version != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {version!r} is not supported (this dronekt reads the integer "
                           f"{FORMAT_VERSION})")
    if m.get("kind", "collect") not in KINDS:
        raise bad("kind", f"not one of {list(KINDS)}")
    if not isinstance(m.get("complete", False), bool):
        raise bad("complete", "not true or false")
    for field in ("shards", "episodes"):
        if not isinstance(m.get(field), list):
            raise bad(field, "not a list")
    for k, e in enumerate(m["shards"]):
        if not isinstance(e, dict):
            raise DatasetError(f"{path}: shards entry {k} is not an object")
        for key, ok, what in (("file", lambda v: isinstance(v, str) and v.endswith(".mcap") and "/" not in v,
                               "a shard's file name in the folder"),
                              ("sha256", lambda v: isinstance(v, str) and len(v) == 64, "a sha256 in hex"),
                              ("bytes", _is_int, "a size in bytes"),
                              ("messages", lambda v: isinstance(v, dict) and all(_is_int(n) for n in v.values()),
                               "message counts per topic"),
                              ("episodes", lambda v: isinstance(v, list) and all(_is_int(i) for i in v),
                               "a list of episode indices")):
            if key in e and not ok(e[key]):
                raise DatasetError(f"{path}: shards entry {k}: {key} is {short_repr(e[key])}, not {what}")
    files = [e.get("file") for e in m["shards"]]
    if len(set(files)) != len(files):
        raise DatasetError(f"{path}: a shard is listed twice")
    for k, e in enumerate(m["episodes"]):
        if not isinstance(e, dict):
            raise DatasetError(f"{path}: episodes entry {k} is not an object")
        for key, ok, what in (("index", _is_int, "an index"), ("shard", lambda v: isinstance(v, str), "a file name"),
                              ("seed", _is_int, "a world seed"), ("length", lambda v: _is_int(v, 1), "a step count"),
                              ("return", _is_num, "a finite number"), ("success", lambda v: isinstance(v, bool),
                                                                       "true or false"),
                              ("start_ns", lambda v: _is_int(v, 0, 2**63 - 1), "a log time in ns"),
                              ("end_ns", lambda v: _is_int(v, 0, 2**63 - 1), "a log time in ns"),
                              ("outcome", lambda v: isinstance(v, str), "an outcome's name")):
            if key in e and not ok(e[key]):
                raise DatasetError(f"{path}: episodes entry {k}: {key} is {short_repr(e[key])}, not {what}")
    eps = m["episodes"]
    for k, e in enumerate(m["shards"]):
        held = sorted(x.get("index") for x in eps if x.get("shard") == e.get("file"))
        if "episodes" in e and sorted(e["episodes"]) != held:
            raise DatasetError(f"{path}: shards entry {k} lists episodes {short_repr(e['episodes'])} where the "
                               f"episodes say it holds {short_repr(held)}")
    counts = m.get("counts")
    if not isinstance(counts, dict):
        raise bad("counts", "not an object of counts (episodes, steps, shards, successes)")
    actual = {"episodes": len(eps), "shards": len(m["shards"]), "steps": sum(e.get("length", 0) for e in eps),
              "successes": sum(bool(e.get("success")) for e in eps)}
    for key, n in actual.items():
        if not _is_int(counts.get(key)) or counts[key] != n:
            raise bad(f"counts.{key}", f"where its lists hold {n}")
    rate = actual["successes"] / len(eps) if eps else None
    if m.get("success_rate") != rate and not (rate is not None and _is_num(m.get("success_rate"))
                                               and abs(m["success_rate"] - rate) < 1e-9):
        raise bad("success_rate", f"where its episodes give {rate!r}")
    for field, ok, what in (("seed_base", _is_int, "a world seed"),
                            ("n_actions", lambda v: v == ACTIONS, f"the {ACTIONS} actions"),
                            ("source_obs_dim", lambda v: _is_int(v, 1), "a vector's length"),
                            ("agent_hz", lambda v: _is_int(v, 1), "a rate in Hz"),
                            ("deterministic", lambda v: isinstance(v, bool), "true or false"),
                            ("workers", lambda v: _is_int(v, 1), "a count of processes")):
        if field in m and not ok(m[field]):
            raise bad(field, f"not {what}")
    if "target_episodes" in m and not _is_int(m["target_episodes"], 1):
        raise bad("target_episodes", "not a positive episode count")
    if m.get("success_rate") is not None and not (_is_num(m["success_rate"]) and 0 <= m["success_rate"] <= 1):
        raise bad("success_rate", "not a fraction from 0 to 1")
    if "bytes" in m and not _is_int(m["bytes"], 0, 2**62):
        raise bad("bytes", "not a size in bytes")
    for field in ("collect_seconds", "collect_cpu_seconds"):  # None: written before they were recorded
        if m.get(field) is not None and not (_is_num(m[field]) and 0 <= m[field] < 1e9):
            raise bad(field, "not a number of seconds")
    if "views" in m and not (isinstance(m["views"], list) and m["views"] and set(m["views"]) <= set(IMAGE_VIEWS)):
        raise bad("views", f"not a list of the views {list(IMAGE_VIEWS)}")
    if "cwd" in m and not (isinstance(m["cwd"], str) and os.path.isabs(m["cwd"])):
        raise bad("cwd", "not the absolute path of the folder the collection ran in")
    for agent in ("source", "actor"):
        a = m.get(agent)
        if agent == "actor" and a is None:
            continue
        if not (isinstance(a, dict) and isinstance(a.get("path"), str) and isinstance(a.get("task"), str)
                and isinstance(a.get("sha256"), str)):
            raise bad(agent, "not the record of an agent (its path, task and sha256)")


def short_repr(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
