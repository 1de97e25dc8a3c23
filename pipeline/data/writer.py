"""Phase 1's shard writer: one MCAP file of whole episodes, each step's protobuf messages (the step, the
camera frames and calibration, the drone's transforms) under the dataset's schemas."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.writer import Writer

from dronekt.pipeline.config import EnvConfig
from dronekt.pipeline.data.format import (
    FORMAT_VERSION,
    FRAME_CAMERA,
    FRAME_DRONE,
    FRAME_WORLD,
    METADATA_NAME,
    TOPIC_CALIBRATION,
    TOPIC_DEPTH,
    TOPIC_RGB,
    TOPIC_STEP,
    TOPIC_TF,
)
from dronekt.pipeline.runinfo import sha256
from dronekt.schemas.dronekt_pb2 import Step


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _stamp(msg, ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(ns, 1_000_000_000)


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
