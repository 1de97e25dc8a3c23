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
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from dronekt.pipeline.config import EnvConfig, recorded_world
from dronekt.pipeline.data.format import (
    ACTIONS,
    EPISODE_KEYS,
    FORMAT_VERSION,
    FRAME_DRONE,
    MANIFEST,
    METADATA_NAME,
    SHARD_KEYS,
    TOPIC_DEPTH,
    TOPIC_RGB,
    TOPIC_STEP,
    TOPIC_TF,
    check_manifest,
)
from dronekt.pipeline.errors import ConfigError, DatasetError
from dronekt.pipeline.runinfo import read_json, same_agent, sha256
from dronekt.pipeline.sim.views import IMAGE_VIEWS, image_view
from dronekt.schemas.dronekt_pb2 import Step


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

    def check_shard(self, name: str) -> Path:
        """The shard's path, once its size, sha256 and world are the manifest's (checked once per Dataset with
        `verify`); a DatasetError that names it where they are not."""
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
        path = self.check_shard(name)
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
            path = self.check_shard(name)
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


def dataset_source(dataset: Dataset) -> Path:
    """The source agent that labelled a dataset, to label rounds or to distil from: the same file, or none."""
    src = dataset.manifest["source"]
    path = Path(src["path"])
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the source agent of {dataset.root} is not there; relabel rounds and "
                                "distillation need it")
    if not same_agent(path, src):
        raise DatasetError(f"{path}: not the source agent that collected {dataset.root} (other weights)")
    return path
