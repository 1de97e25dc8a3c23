"""Logged episodes in MCAP: the one storage interface (write shards, read, validate, export).

A dataset is a folder of MCAP shards and a manifest.json (the standard: datasets/README.md).
Each shard holds whole episodes, is written under a temporary name and renamed when
complete, and carries the dataset's description in its metadata records.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer

from dronekt.pipeline.config import EnvConfig, recorded_world
from dronekt.pipeline.errors import ConfigError, DatasetError
from dronekt.pipeline.runinfo import read_json, sha256, write_json
from dronekt.pipeline.views import IMAGE_VIEWS, image_view
from dronekt.schemas.dronekt_pb2 import Step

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


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _stamp(msg, ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(ns, 1_000_000_000)


# ---- writing --------------------------------------------------------------------------------
def _transform(child: str, position: np.ndarray, quaternion: np.ndarray, ns: int) -> FrameTransform:
    tf = FrameTransform(parent_frame_id=FRAME_WORLD, child_frame_id=child)
    _stamp(tf, ns)
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in position)
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in quaternion)
    return tf


class ShardWriter:
    """Writes one shard under `<name>.tmp`; `close()` renames it and returns its manifest entry."""

    def __init__(self, path: Path, description: dict[str, Any], cfg: EnvConfig) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.file = open(self.tmp, "wb")
        self.writer = Writer(self.file, chunk_size=4 * 1024 * 1024)
        self.description = description
        self.cfg = cfg
        self.counts: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.last_ns = -1

    def _write(self, topic: str, msg, ns: int) -> None:
        self.writer.write_message(topic, msg, log_time=ns, publish_time=ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def next_episode_ns(self) -> int:
        """An episode starts one agent step after the one before it ended."""
        return 0 if self.last_ns < 0 else self.last_ns + _ns(1.0 / self.cfg.agent_hz)

    def write_step(self, ns: int, step: Step, rgb: np.ndarray, depth_mm: np.ndarray,
                   position: np.ndarray, quaternion: np.ndarray,
                   camera: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One step: the Step message, the two frames, the world->camera transform (where `camera`,
        its position and quaternion, is given) and last the world->drone transform."""
        if ns <= self.last_ns:
            raise ValueError(f"{self.tmp}: log time {ns} ns is not after {self.last_ns} ns")
        n = self.cfg.image_size
        if rgb.shape != (n, n, 3) or rgb.dtype != np.uint8 or depth_mm.shape != (n, n) or depth_mm.dtype != np.uint16:
            raise ValueError(f"{self.tmp}: a step needs one rgb8 frame ({n}, {n}, 3) uint8 and one depth frame "
                             f"({n}, {n}) uint16 in mm, got {rgb.shape} {rgb.dtype} and {depth_mm.shape} "
                             f"{depth_mm.dtype}")
        if not self.counts.get(TOPIC_CALIBRATION):
            self._write(TOPIC_CALIBRATION, self._calibration(ns), ns)
        _stamp(step, ns)
        self._write(TOPIC_STEP, step, ns)
        h, w = depth_mm.shape
        for topic, data, encoding, step_bytes in ((TOPIC_RGB, rgb, "rgb8", w * 3),
                                                  (TOPIC_DEPTH, depth_mm, "16UC1", w * 2)):
            msg = RawImage(frame_id=FRAME_CAMERA, width=w, height=h, encoding=encoding, step=step_bytes,
                           data=np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<")).tobytes())
            _stamp(msg, ns)
            self._write(topic, msg, ns)
        if camera is not None:  # so that the images sit on the drone in Foxglove and Rerun
            self._write(TOPIC_TF, _transform(FRAME_CAMERA, *camera, ns), ns)
        self._write(TOPIC_TF, _transform(FRAME_DRONE, position, quaternion, ns), ns)  # a step's last message
        self.last_ns = ns

    def _calibration(self, ns: int) -> CameraCalibration:
        """Pinhole intrinsics of the 84x84 frames (4:3 field of view squeezed into a square image)."""
        n = self.cfg.image_size
        fy = (n / 2) / math.tan(math.radians(self.cfg.fov_deg) / 2)
        fx = fy * 3 / 4  # the horizontal field of view is 4/3 wider on the same pixel count
        msg = CameraCalibration(frame_id=FRAME_CAMERA, width=n, height=n, distortion_model="plumb_bob",
                                D=[0.0] * 5, K=[fx, 0, n / 2, 0, fy, n / 2, 0, 0, 1],
                                R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[fx, 0, n / 2, 0, 0, fy, n / 2, 0, 0, 0, 1, 0])
        _stamp(msg, ns)
        return msg

    def end_episode(self, entry: dict[str, Any]) -> None:
        self.episodes.append(entry)

    def close(self) -> dict[str, Any]:
        self.writer.add_metadata(METADATA_NAME, {
            "format_version": str(FORMAT_VERSION),
            "description": json.dumps(self.description),
            "episodes": json.dumps(self.episodes),
        })
        self.writer.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp, self.path)
        return {"file": self.path.name, "sha256": sha256(self.path), "bytes": self.path.stat().st_size,
                "messages": dict(sorted(self.counts.items())), "episodes": [e["index"] for e in self.episodes]}

    def abort(self) -> None:
        self.file.close()
        self.tmp.unlink(missing_ok=True)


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


# ---- reading --------------------------------------------------------------------------------
KINDS = ("collect", "relabel", "eval")  # who flew: the source, a target agent the source labels, an evaluation
MAX_COUNT = 2**31 - 1  # beyond any real dataset: a count above it is a damaged or hand-edited manifest


def _is_int(v: Any, low: int = 0, high: int = MAX_COUNT) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and low <= v <= high


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_manifest(m: dict[str, Any], path: Path) -> None:
    """Every field of a manifest that dronekt reads, of the type and range datasets/README.md gives, and
    its counts those of its lists: a DatasetError naming the first field that is not."""
    def bad(field: str, what: str) -> DatasetError:
        return DatasetError(f"{path}: {field} is {_short(m_get(field))}, {what}")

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
                raise DatasetError(f"{path}: shards entry {k}: {key} is {_short(e[key])}, not {what}")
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
                raise DatasetError(f"{path}: episodes entry {k}: {key} is {_short(e[key])}, not {what}")
    eps = m["episodes"]
    for k, e in enumerate(m["shards"]):
        held = sorted(x.get("index") for x in eps if x.get("shard") == e.get("file"))
        if "episodes" in e and sorted(e["episodes"]) != held:
            raise DatasetError(f"{path}: shards entry {k} lists episodes {_short(e['episodes'])} where the episodes "
                               f"say it holds {_short(held)}")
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


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."

@dataclass
class Episode:
    index: int
    shard: str
    seed: int
    length: int
    ret: float
    success: bool
    start_ns: int
    end_ns: int
    outcome: str


@dataclass
class Frames:
    """Arrays of the steps of some episodes, in (episode, step) order."""

    source_obs: np.ndarray  # (N, D) float32
    logits: np.ndarray  # (N, A) float32
    value: np.ndarray  # (N,) float32
    action: np.ndarray  # (N,) int64
    reward: np.ndarray  # (N,) float32
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    episode: np.ndarray  # (N,) int64
    step: np.ndarray  # (N,) int64
    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth_mm: np.ndarray  # (N, H, W) uint16
    far_mm: int

    def view(self, name: str) -> np.ndarray:
        """An image view, by the same function the env uses."""
        return image_view(name, self.rgb, self.depth_mm, self.far_mm)


class Dataset:
    """Open a dataset folder: `Dataset(path).episodes`, `.steps(k)`, `.load(episodes)`, `.validate()`."""

    def __init__(self, root: str | Path, verify: bool = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such dataset folder")
        self.manifest_path = self.root / MANIFEST
        if not self.manifest_path.is_file():
            raise DatasetError(f"{self.manifest_path}: missing; not a dronekt dataset (or its collection never "
                               "finished a shard)")
        try:
            self.manifest = read_json(self.manifest_path)
        except ValueError as err:
            raise DatasetError(str(err)) from None
        if not isinstance(self.manifest, dict):
            raise DatasetError(f"{self.manifest_path}: a JSON {type(self.manifest).__name__}, not the manifest's "
                               "object (datasets/README.md)")
        for key in ["env_config", "shards", "episodes"]:
            if key not in self.manifest:
                raise DatasetError(f"{self.manifest_path}: no {key!r}")
        check_manifest(self.manifest, self.manifest_path)
        try:
            self.env_config = recorded_world(self.manifest["env_config"], str(self.manifest_path))
        except ConfigError as err:
            raise DatasetError(str(err)) from None
        self.verify = verify
        self._verified: set[str] = set()
        self.shards = {s["file"]: s for s in self._entries("shards", SHARD_KEYS)}
        self.episodes = [Episode(e["index"], e["shard"], e["seed"], e["length"], e["return"], e["success"],
                                 e["start_ns"], e["end_ns"], e.get("outcome", ""))
                         for e in self._entries("episodes", EPISODE_KEYS)]
        for e in self.episodes:
            if e.shard not in self.shards:
                raise DatasetError(f"{self.manifest_path}: episode {e.index} is in shard {e.shard!r}, "
                                   "which the manifest does not list")
        for name in self.shards:
            if not (self.root / name).is_file():
                raise DatasetError(f"{self.root / name}: shard listed in the manifest is missing")

    def _entries(self, key: str, required: tuple[str, ...]) -> list[dict]:
        """The manifest's list under `key`, each entry with every `required` field, or an error naming it."""
        entries = self.manifest[key]
        if not isinstance(entries, list):
            raise DatasetError(f"{self.manifest_path}: {key!r} is not a list")
        for k, entry in enumerate(entries):
            missing = [f for f in required if not isinstance(entry, dict) or f not in entry]
            if missing:
                raise DatasetError(f"{self.manifest_path}: {key} entry {k} has no {', '.join(map(repr, missing))}")
        return entries

    def size_problems(self) -> list[str]:
        """Shards whose size is not the manifest's (a cheap look, no checksums: see validate)."""
        return [f"{name}: {(self.root / name).stat().st_size} bytes, the manifest says {entry['bytes']}"
                for name, entry in sorted(self.shards.items()) if (self.root / name).stat().st_size != entry["bytes"]]

    def __len__(self) -> int:
        return sum(e.length for e in self.episodes)

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.manifest.get("views", IMAGE_VIEWS))

    def episode(self, index: int) -> Episode:
        for e in self.episodes:
            if e.index == index:
                return e
        raise DatasetError(f"{self.root}: no episode {index} (the dataset has {len(self.episodes)} episodes, "
                       f"indices {self.episodes[0].index if self.episodes else '-'}.."
                       f"{self.episodes[-1].index if self.episodes else '-'})")

    def _check_shard(self, name: str) -> Path:
        path = self.root / name
        if not path.is_file():
            raise DatasetError(f"{path}: shard listed in the manifest is missing")
        if self.verify and name not in self._verified:
            entry = self.shards[name]
            if path.stat().st_size != entry["bytes"]:
                raise DatasetError(f"{path}: {path.stat().st_size} bytes where the manifest says {entry['bytes']} "
                                   "(truncated or replaced)")
            if sha256(path) != entry["sha256"]:
                raise DatasetError(f"{path}: sha256 does not match the manifest (the file is damaged)")
            self._check_world(path, self._metadata(path))
            self._verified.add(name)
        return path

    @staticmethod
    def _metadata(path: Path) -> dict[str, str] | None:
        """The shard's dronekt metadata record (None where it has none)."""
        try:
            with open(path, "rb") as f:
                return next((m.metadata for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME), None)
        except Exception as err:  # mcap raises several types on damaged input
            raise DatasetError(f"{path}: unreadable MCAP ({type(err).__name__}: {err})") from None

    def _check_world(self, path: Path, meta: dict[str, str] | None) -> None:
        """The shard records the world it was flown in: the manifest must say the same one."""
        try:
            world = json.loads(meta["description"])["env_config"] if meta else None
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{path}: its metadata has no readable description of its world") from None
        if world is not None and EnvConfig.from_dict(world) != self.env_config:
            diff = {k: (v, world.get(k)) for k, v in self.env_config.to_dict().items() if world.get(k) != v}
            told = ", ".join(f"{k}: {b!r} in the shard, {a!r} in the manifest" for k, (a, b) in diff.items())
            raise DatasetError(f"{path}: flown in another world than the manifest says ({told})")

    def _messages(self, name: str, start_ns: int | None = None, end_ns: int | None = None):
        path = self._check_shard(name)
        try:
            with open(path, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                # File order is write order (log time within a shard); sorting by time would only cost.
                yield from reader.iter_messages(start_time=start_ns, log_time_order=False,
                                                end_time=None if end_ns is None else end_ns + 1)
        except DatasetError:
            raise
        except Exception as err:  # mcap raises several types on damaged input
            raise DatasetError(f"{path}: unreadable MCAP ({type(err).__name__}: {err})") from None

    def steps(self, index: int) -> Iterator[dict[str, Any]]:
        """The steps of one episode: Step message, rgb, depth_mm, position and quaternion."""
        e = self.episode(index)
        record: dict[str, Any] = {}
        for _, channel, message in self._messages(e.shard, e.start_ns, e.end_ns):
            topic = channel.topic
            if topic == TOPIC_STEP:
                record["step"] = Step.FromString(message.data)
            elif topic in (TOPIC_RGB, TOPIC_DEPTH):
                img = RawImage.FromString(message.data)
                dtype, shape = (np.uint8, (img.height, img.width, 3)) if img.encoding == "rgb8" else \
                    (np.dtype("<u2"), (img.height, img.width))
                record["rgb" if topic == TOPIC_RGB else "depth_mm"] = np.frombuffer(img.data, dtype).reshape(shape)
            elif topic == TOPIC_TF:
                tf = FrameTransform.FromString(message.data)
                if tf.child_frame_id != FRAME_DRONE:  # the camera's: derived from the drone's pose
                    continue
                record["position"] = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
                record["quaternion"] = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
                yield record  # the transform is the last message of a step
                record = {}

    def load(self, episodes: list[int] | None = None) -> Frames:
        """All steps of the given episodes (default all) as arrays; frames stay uint8 / uint16."""
        wanted = {e.index: e for e in self.episodes} if episodes is None else {i: self.episode(i) for i in episodes}
        by_shard: dict[str, list[Episode]] = {}
        for e in wanted.values():
            by_shard.setdefault(e.shard, []).append(e)
        steps: list[Step] = []
        rgb: list[bytes] = []
        depth: list[bytes] = []
        for shard in sorted(by_shard):
            keep = {e.index for e in by_shard[shard]}
            take = False
            for _, channel, message in self._messages(shard):
                topic = channel.topic
                if topic == TOPIC_STEP:
                    step = Step.FromString(message.data)
                    take = step.episode in keep
                    if take:
                        steps.append(step)
                elif take and topic == TOPIC_RGB:
                    rgb.append(RawImage.FromString(message.data).data)
                elif take and topic == TOPIC_DEPTH:
                    depth.append(RawImage.FromString(message.data).data)
        n = len(steps)
        expected = sum(e.length for e in wanted.values())
        if n != expected or len(rgb) != n or len(depth) != n:
            raise DatasetError(f"{self.root}: the shards hold {n} steps ({len(rgb)} rgb, {len(depth)} depth frames) "
                               f"of these episodes where the manifest says {expected}")
        size = self.env_config.image_size
        order = np.lexsort(([s.step for s in steps], [s.episode for s in steps]))
        frames = Frames(
            source_obs=np.array([s.source_obs for s in steps], dtype=np.float32).reshape(n, -1),
            logits=np.array([s.logits for s in steps], dtype=np.float32).reshape(n, -1),
            value=np.array([s.value for s in steps], dtype=np.float32),
            action=np.array([s.action for s in steps], dtype=np.int64),
            reward=np.array([s.reward for s in steps], dtype=np.float32),
            terminated=np.array([s.terminated for s in steps], dtype=bool),
            truncated=np.array([s.truncated for s in steps], dtype=bool),
            episode=np.array([s.episode for s in steps], dtype=np.int64),
            step=np.array([s.step for s in steps], dtype=np.int64),
            rgb=np.frombuffer(b"".join(rgb), np.uint8).reshape(n, size, size, 3),
            depth_mm=np.frombuffer(b"".join(depth), np.dtype("<u2")).reshape(n, size, size),
            far_mm=self.env_config.far_mm,
        )
        if not np.array_equal(order, np.arange(n)):
            frames = Frames(**{k: (v[order] if isinstance(v, np.ndarray) else v) for k, v in vars(frames).items()})
        return frames

    def validate(self) -> list[str]:
        """Check everything; return what was checked. Raises DatasetError on the first problem:
        an unfinished collection, a shard that is missing, damaged or not the manifest's, and any
        NaN or infinite label (logits, value), named by shard, episode and step."""
        if not self.manifest.get("complete"):
            target = self.manifest.get("target_episodes", "?")
            raise DatasetError(f"{self.manifest_path}: INCOMPLETE: its collection did not finish ({len(self.episodes)} "
                               f"of {target} episodes); finish it with `dronekt collect ... --resume`")
        checked = []
        on_disk = {p.name for p in self.root.glob("*.mcap")}
        extra = sorted(on_disk - set(self.shards))
        if extra:
            raise DatasetError(f"{self.root / extra[0]}: shard on disk that the manifest does not list")
        listed = sorted(e.index for e in self.episodes)
        if len(set(listed)) != len(listed):
            raise DatasetError(f"{self.manifest_path}: an episode index appears twice")
        for name, entry in sorted(self.shards.items()):
            path = self._check_shard(name)
            counts: dict[str, int] = {}
            meta = None
            try:
                with open(path, "rb") as f:
                    reader = make_reader(f, validate_crcs=True)
                    for _, channel, message in reader.iter_messages():
                        counts[channel.topic] = counts.get(channel.topic, 0) + 1
                        if channel.topic == TOPIC_STEP:
                            _check_step(path, Step.FromString(message.data), self.manifest)
                    for m in reader.iter_metadata():
                        if m.name == METADATA_NAME:
                            meta = m.metadata
            except DatasetError:
                raise
            except Exception as err:
                raise DatasetError(f"{path}: unreadable MCAP ({type(err).__name__}: {err})") from None
            if counts != entry["messages"]:
                raise DatasetError(f"{path}: message counts {counts} disagree with the manifest's {entry['messages']}")
            if meta is None or meta.get("format_version") != str(FORMAT_VERSION):
                raise DatasetError(f"{path}: no dronekt metadata of format version {FORMAT_VERSION}")
            self._check_world(path, meta)
            described = json.loads(meta["description"])
            # (code_revision may differ: a collection resumed by newer code goes on with its shards)
            differ = sorted(k for k, v in described.items() if self.manifest.get(k) != v and k != "code_revision")
            if differ:  # the shard's description is what it was flown with; the manifest copies it
                raise DatasetError(f"{self.manifest_path}: {', '.join(differ)} differ from shard {name}'s "
                                   "description of its collection")
            recorded = sorted(json.loads(meta["episodes"]), key=lambda e: e["index"])
            shard_eps = [e["index"] for e in recorded]
            manifest_eps = sorted(e.index for e in self.episodes if e.shard == name)
            if shard_eps != manifest_eps:
                raise DatasetError(f"{path}: holds episodes {shard_eps} where the manifest says {manifest_eps}")
            listed = {e["index"]: e for e in self.manifest["episodes"] if e["shard"] == name}
            for e in recorded:  # the shard's own record of each episode is the truth the manifest copies
                diff = sorted(k for k, v in e.items() if listed[e["index"]].get(k) != v)
                if diff:
                    raise DatasetError(f"{self.manifest_path}: episode {e['index']}'s {', '.join(diff)} differ from "
                                       f"its shard {name}'s record")
            steps = sum(e.length for e in self.episodes if e.shard == name)
            if counts.get(TOPIC_STEP, 0) != steps:
                raise DatasetError(f"{path}: {counts.get(TOPIC_STEP, 0)} steps where the episodes sum to {steps}")
            checked.append(f"{name}: sha256 ok, {sum(counts.values())} messages, {len(shard_eps)} episodes")
        return checked


def _check_step(path: Path, step: Step, manifest: dict[str, Any]) -> None:
    """A step's labels are what Phase 2 can train on: one logit per action and the source's whole
    observation (the manifest's counts), all finite."""
    n_actions, obs_dim = manifest.get("n_actions", ACTIONS), manifest.get("source_obs_dim")
    if len(step.logits) != n_actions:
        raise DatasetError(f"{path}: episode {step.episode}, step {step.step}: {len(step.logits)} logits where the "
                           f"dataset has {n_actions} actions")
    if obs_dim is not None and step.source_obs and len(step.source_obs) != obs_dim:
        raise DatasetError(f"{path}: episode {step.episode}, step {step.step}: a source observation of "
                           f"{len(step.source_obs)} values where the dataset says {obs_dim}")
    if not (np.isfinite(step.logits).all() and math.isfinite(step.value)):
        raise DatasetError(f"{path}: episode {step.episode}, step {step.step}: NaN or infinite labels "
                           f"(logits {list(step.logits)}, value {step.value})")


def export_npz(dataset: Dataset, out: str | Path) -> dict[str, tuple]:
    """Every array of the dataset in one .npz, after a full validate (nothing is written before)."""
    out = Path(out)
    if out.is_dir():
        raise DatasetError(f"{out}: a folder; export writes one .npz file (e.g. {out / 'dataset.npz'})")
    dataset.validate()
    frames = dataset.load()
    arrays = {
        "obs_rgb": frames.view("rgb"), "obs_depth": frames.view("depth"), "obs_rgbd": frames.view("rgbd"),
        "depth_mm": frames.depth_mm, "source_obs": frames.source_obs, "logits": frames.logits,
        "value": frames.value, "action": frames.action, "reward": frames.reward,
        "terminated": frames.terminated, "truncated": frames.truncated, "episode": frames.episode,
        "step": frames.step,
    }
    tmp = out.with_name(out.name + ".tmp.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)  # after a failure: no half file is left
    return {k: (v.shape, str(v.dtype)) for k, v in arrays.items()}
