"""Foxglove-viewable JSON messages built from zenav messages.

Every function returns plain dicts that follow the official Foxglove JSON schemas in
``recorder/foxglove_schemas/`` field for field (timestamps ``{"sec", "nsec"}``, poses as
position + quaternion). Frames: ``world`` (the simulator's fixed frame, z up) and
``actor<id>/base`` (the robot base: x forward, y left), linked by a FrameTransform so the
3D panel places each LaserScan where the robot is.
"""

from __future__ import annotations

import base64
import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image  # Pillow comes with matplotlib; only image channels need it

from deploy.runtime.config import RunConfig
from protocol.camera import beam_angles
from protocol.messages import DepthRequest, EpisodeStats, Metrics

WORLD_FRAME = "world"


def base_frame(actor_id: int) -> str:
    """The frame of actor ``actor_id``'s robot base: ``actor<id>/base``."""
    return f"actor{actor_id}/base"


def topic(actor_id: int, what: str) -> str:
    """Foxglove channel topic ``/actor<id>/<what>`` (pose, scan, tf, camera)."""
    return f"/actor{actor_id}/{what}"


def stamp(time_ns: int) -> dict[str, int]:
    """A Foxglove ``time`` ({sec, nsec}) from Unix time in ns (clamped at 0)."""
    sec, nsec = divmod(max(int(time_ns), 0), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _yaw_quaternion(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


_ORIGIN = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
           "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


@dataclass(frozen=True)
class ScanGeometry:
    """Bearing of the first and last range of a scan (rad, counter-clockwise from the
    robot's x axis). zenav orders beams right to left, so ``start_angle < end_angle``.

    Foxglove spaces a scan's ranges evenly between the two; the pseudo-laser beams of a
    camera are even in image columns, not in angle, so inner beams are drawn up to a few
    degrees off (about 3 deg at 80 deg HFOV), which is fine for viewing."""

    start_angle: float
    end_angle: float

    @classmethod
    def from_config(cls, cfg: RunConfig) -> ScanGeometry:
        """Laser mode: ``n_beams`` evenly over ``fov_deg`` (a full circle does not repeat
        its first beam); camera mode: the pseudo-laser beams of :func:`beam_angles`."""
        n, laser = cfg.env.n_beams, cfg.laser
        if cfg.env.obs == "camera":
            a = beam_angles(n, cfg.camera.width, cfg.camera.hfov_deg)
            return cls(float(a[0]), float(a[-1]))
        if n == 1:
            return cls(0.0, 0.0)
        if laser.fov_deg >= 360.0:
            return cls(-math.pi, math.pi - 2.0 * math.pi / n)
        half = math.radians(laser.fov_deg) / 2.0
        return cls(-half, half)


def pose_in_frame(time_ns: int, x: float, y: float, yaw: float) -> dict[str, Any]:
    """foxglove.PoseInFrame of a robot at (x, y) m with heading ``yaw`` rad in ``world``."""
    return {"timestamp": stamp(time_ns), "frame_id": WORLD_FRAME,
            "pose": {"position": {"x": x, "y": y, "z": 0.0},
                     "orientation": _yaw_quaternion(yaw)}}


def frame_transform(time_ns: int, actor_id: int, x: float, y: float, yaw: float
                    ) -> dict[str, Any]:
    """foxglove.FrameTransform ``world -> actor<id>/base``."""
    return {"timestamp": stamp(time_ns), "parent_frame_id": WORLD_FRAME,
            "child_frame_id": base_frame(actor_id),
            "translation": {"x": x, "y": y, "z": 0.0}, "rotation": _yaw_quaternion(yaw)}


def laser_scan(time_ns: int, actor_id: int, ranges_m: list[float], geometry: ScanGeometry
               ) -> dict[str, Any]:
    """foxglove.LaserScan in ``actor<id>/base``; ``ranges_m`` in metres, right to left."""
    return {"timestamp": stamp(time_ns), "frame_id": base_frame(actor_id), "pose": _ORIGIN,
            "start_angle": geometry.start_angle, "end_angle": geometry.end_angle,
            "ranges": ranges_m, "intensities": []}


def compressed_image(time_ns: int, frame: DepthRequest, fmt: str = "jpeg",
                     quality: int = 85) -> dict[str, Any]:
    """foxglove.CompressedImage of a camera frame (``frame.rgb`` (H, W, 3) uint8) encoded
    as ``fmt`` (``jpeg`` or ``png``) with Pillow; ``data`` is base64, as the schema says."""
    buf = io.BytesIO()
    image = Image.fromarray(np.ascontiguousarray(frame.rgb), mode="RGB")
    if fmt == "jpeg":
        image.save(buf, format="JPEG", quality=quality)
    elif fmt == "png":
        image.save(buf, format="PNG", compress_level=1)
    else:
        raise ValueError(f"image format {fmt!r} is not one of ['jpeg', 'png']")
    return {"timestamp": stamp(time_ns), "frame_id": f"actor{frame.actor_id}/camera",
            "data": base64.b64encode(buf.getvalue()).decode("ascii"), "format": fmt}


def episode_json(msg: EpisodeStats) -> dict[str, Any]:
    """The ``/episodes`` JSON message (schema ``zenav.json.Episode``) of one EpisodeStats."""
    return {"timestamp": stamp(msg.time_ns), "actor_id": msg.actor_id, "episode": msg.episode,
            "episode_return": msg.episode_return, "length": msg.length,
            "goals_reached": msg.goals_reached, "outcome": msg.outcome,
            "policy_version": msg.policy_version, "env_steps": msg.env_steps,
            "wall_time_s": msg.wall_time_s}


def metrics_json(msg: Metrics) -> dict[str, Any]:
    """The ``/metrics/<component>`` JSON message (schema ``zenav.json.Metrics``)."""
    return {"timestamp": stamp(msg.time_ns), "component": msg.component,
            "values": dict(msg.values)}


def row_times(prev_sent_ns: int | None, sent_ns: int, n: int) -> np.ndarray:
    """Estimated wall time (ns, int64, shape (n,)) of each of the n rows of a batch sent
    at ``sent_ns``: evenly spread after the actor's previous batch (``prev_sent_ns``),
    so a replayed scan moves smoothly; all at ``sent_ns`` without a previous batch."""
    if prev_sent_ns is None or prev_sent_ns >= sent_ns:
        return np.full(n, sent_ns, dtype=np.int64)
    step = (sent_ns - prev_sent_ns) / n
    return (prev_sent_ns + step * np.arange(1, n + 1)).astype(np.int64)
