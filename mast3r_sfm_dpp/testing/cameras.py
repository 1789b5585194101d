"""Camera trajectories of the synthetic scenes: arcs and rings around the room centre, street sequences.

Rings: cameras on an arc or a full ring of radius ``radius`` that look at the room centre (jittered in
height, roll and look-at point); ``components=2`` adds the opposite arc. Street: forward-looking cameras along
a rounded square inside the room, ``laps`` times (each lap slightly shifted: the later laps revisit the
earlier ones), as a street sequence with loop closures.
"""
from __future__ import annotations

import numpy as np

from mast3r_sfm_dpp.core.geometry import rotation_about_axis
from mast3r_sfm_dpp.testing.config import SyntheticConfig


def look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """(4, 4) cam2world of a camera at ``position`` looking at ``target`` (world y up), rolled by ``roll`` rad."""
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward], 1) @ rotation_about_axis(np.array([0.0, 0, 1]), roll)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = rot, position
    return c2w


def _street_point(cfg: SyntheticConfig, u: np.ndarray, inset: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) in the x/z plane and unit travel directions (N, 2) at fractions ``u`` of a
    counter-clockwise rounded square (half-size ``street_half - inset``, corner radius a third of it)."""
    h = cfg.street_half - inset
    r = h / 3
    straight, arc = 2 * (h - r), np.pi * r / 2
    total = 4 * (straight + arc)
    t = (np.asarray(u) % 1.0) * total
    side, t = np.divmod(t, straight + arc)
    pos, tang = np.zeros(t.shape + (2,)), np.zeros(t.shape + (2,))
    on_arc = t > straight
    # side 0 runs along +x at z = -h, then turns towards +z, and so on (rotated by 90 degrees per side)
    local_pos = np.where(on_arc[..., None],
                         np.stack([(h - r) + r * np.sin((t - straight) / r),
                                   -(h - r) - r * np.cos((t - straight) / r)], -1),
                         np.stack([-(h - r) + t, np.full_like(t, -h)], -1))
    local_tan = np.where(on_arc[..., None],
                         np.stack([np.cos((t - straight) / r), np.sin((t - straight) / r)], -1),
                         np.stack([np.ones_like(t), np.zeros_like(t)], -1))
    ang = side * np.pi / 2
    c, s_ = np.cos(ang), np.sin(ang)
    pos[..., 0] = c * local_pos[..., 0] - s_ * local_pos[..., 1]
    pos[..., 1] = s_ * local_pos[..., 0] + c * local_pos[..., 1]
    tang[..., 0] = c * local_tan[..., 0] - s_ * local_tan[..., 1]
    tang[..., 1] = s_ * local_tan[..., 0] + c * local_tan[..., 1]
    return pos, tang


def _street_perimeter(cfg: SyntheticConfig) -> float:
    h = cfg.street_half
    r = h / 3
    return 4 * (2 * (h - r) + np.pi * r / 2)


def _street_cameras(cfg: SyntheticConfig, rng: np.random.Generator) -> list[np.ndarray]:
    n, laps = cfg.n_images, max(cfg.laps, 1)
    poses = []
    yaw = np.radians(cfg.look_yaw_deg)
    for k in range(n):
        if cfg.street_step is not None:
            along = k * cfg.street_step / _street_perimeter(cfg)
        else:
            along = k * laps / n
        lap, u = int(along), along % 1.0
        (x, z), (tx, tz) = _street_point(cfg, np.array(u), 0.25 * lap)
        # turn the view from the direction of travel towards the outside (the travel is counter-clockwise)
        fx, fz = np.cos(-yaw) * tx - np.sin(-yaw) * tz, np.sin(-yaw) * tx + np.cos(-yaw) * tz
        y = -0.1 * lap + rng.normal(0, cfg.height_jitter)
        pos = np.array([x, y, z])
        target = pos + 4.0 * np.array([fx, 0.0, fz]) + np.array([0.0, rng.normal(0, cfg.target_jitter), 0.0])
        poses.append(look_at(pos, target, np.radians(rng.normal(0, cfg.roll_jitter_deg))))
    return poses


def camera_poses(cfg: SyntheticConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) poses (unit scale) and (N,) group ids of all non-isolated cameras."""
    poses, groups = [], []
    n = cfg.n_images
    if cfg.trajectory not in ("ring", "street"):
        raise ValueError(f"trajectory must be 'ring' or 'street', got {cfg.trajectory!r}")
    if cfg.trajectory == "street":
        if cfg.components != 1:
            raise ValueError("the street trajectory has one component")
        poses = _street_cameras(cfg, rng)
        return np.stack(poses), np.zeros(len(poses), np.int64)
    for g in range(cfg.components):
        centre = np.pi * g
        if cfg.span_deg >= 360:
            angles = centre + 2 * np.pi * np.arange(n) / n
        else:
            angles = centre + np.radians(cfg.span_deg) * (np.arange(n) / max(n - 1, 1) - 0.5)
        for a in angles:
            pos = np.array([cfg.radius * np.sin(a), rng.normal(0, cfg.height_jitter), cfg.radius * np.cos(a)])
            target = np.array([rng.normal(0, cfg.target_jitter), 0.0, rng.normal(0, cfg.target_jitter)])
            poses.append(look_at(pos, target, np.radians(rng.normal(0, cfg.roll_jitter_deg))))
            groups.append(g)
    return np.stack(poses), np.array(groups)
