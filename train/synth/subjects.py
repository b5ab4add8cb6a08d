"""Subjects of the synthetic data: random body shape, pose and skin tone, and the camera framing.

A subject is one MakeHuman body (macro shape, pose, melanin, and the seed of its clothes); each view
turns it (yaw within ±45°) in front of the orthographic camera, which `frame_camera` fits around the
turned body. Random streams are keyed by (seed, stream, subject[, view]) only, so subject k is the
same whatever the number of subjects.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hafmat_jax import body


@dataclass(frozen=True)
class Subject:
    """Everything random about one subject (its views add yaw, framing and lighting)."""

    index: int  # position in the dataset; keys the random streams of its views
    name: str
    shape: body.Shape
    pose: dict  # angle name -> degrees
    melanin: float
    look_seed: int


def sample_pose(rng: np.random.Generator) -> dict[str, float]:
    """Moderate random joint angles in degrees (spine, neck, shoulders, elbows, hips, knees)."""
    pose = {
        "spine_bend": rng.uniform(-8, 15),
        "spine_side": rng.uniform(-8, 8),
        "spine_twist": rng.uniform(-15, 15),
        "neck_bend": rng.uniform(-15, 20),
        "neck_side": rng.uniform(-12, 12),
        "neck_twist": rng.uniform(-25, 25),
    }
    for side in ("L", "R"):
        pose[f"shoulder_raise.{side}"] = rng.uniform(-25, 35)
        pose[f"shoulder_swing.{side}"] = rng.uniform(-25, 45)
        pose[f"elbow.{side}"] = rng.uniform(0, 80)
        pose[f"hip_swing.{side}"] = rng.uniform(-20, 35)
        pose[f"hip_spread.{side}"] = rng.uniform(-4, 14)
        pose[f"knee.{side}"] = rng.uniform(0, 55)
    return pose


def pose_rotations(heads: np.ndarray, pose: dict) -> dict[str, np.ndarray]:
    """Bone rotations (rest-pose world axes, about the bone heads) for a pose's joint angles.

    Axes: x is the body's left, y up, z forward. Flexion axes are `bone direction x forward`, so a
    positive angle swings the limb forward (knees: backward).

    Args:
        heads: [B, 3] bone heads of the shaped body.
        pose: angle name -> degrees (`sample_pose`).

    Returns:
        bone name -> [3, 3] rotation.
    """
    assets = body.load_assets()

    def head(name):
        return heads[assets.bone_index(name)]

    def euler(bend, side, twist):
        return (
            body.axis_angle([0, 0, 1], math.radians(side))
            @ body.axis_angle([1, 0, 0], math.radians(bend))
            @ body.axis_angle([0, 1, 0], math.radians(twist))
        )

    forward = np.asarray([0.0, 0.0, 1.0])
    half = {k: pose[k] / 2 for k in ("spine_bend", "spine_side", "spine_twist")}
    rotations = {
        "spine04": euler(half["spine_bend"], half["spine_side"], half["spine_twist"]),
        "spine02": euler(half["spine_bend"], half["spine_side"], half["spine_twist"]),
        "neck01": euler(pose["neck_bend"], pose["neck_side"], pose["neck_twist"]),
    }
    for side, sign in (("L", 1.0), ("R", -1.0)):
        upper = head(f"lowerarm01.{side}") - head(f"upperarm01.{side}")
        fore = head(f"wrist.{side}") - head(f"lowerarm01.{side}")
        thigh = head(f"lowerleg01.{side}") - head(f"upperleg01.{side}")
        shin = head(f"foot.{side}") - head(f"lowerleg01.{side}")
        rotations[f"upperarm01.{side}"] = body.axis_angle(
            np.cross(upper, forward), math.radians(pose[f"shoulder_swing.{side}"])
        ) @ body.axis_angle(forward, sign * math.radians(pose[f"shoulder_raise.{side}"]))
        rotations[f"lowerarm01.{side}"] = body.axis_angle(
            np.cross(fore, forward), math.radians(pose[f"elbow.{side}"])
        )
        rotations[f"upperleg01.{side}"] = body.axis_angle(
            np.cross(thigh, forward), math.radians(pose[f"hip_swing.{side}"])
        ) @ body.axis_angle(forward, sign * math.radians(pose[f"hip_spread.{side}"]))
        rotations[f"lowerleg01.{side}"] = body.axis_angle(
            np.cross(shin, -forward), math.radians(pose[f"knee.{side}"])
        )
    return rotations


def sample_subject(seed: int, index: int) -> Subject:
    """Subject `index` of a dataset with `seed` (independent of how many subjects there are)."""
    rng = np.random.default_rng([seed, 0, index])
    ethnic = rng.dirichlet([1.0, 1.0, 1.0])
    shape = body.Shape(
        gender=float(rng.uniform(0, 1)),
        age=float(0.5 + 0.5 * rng.uniform(0, 1) ** 2),
        muscle=float(rng.uniform(0.15, 0.85)),
        weight=float(rng.uniform(0.1, 0.9)),
        african=float(ethnic[0]),
        asian=float(ethnic[1]),
        caucasian=float(ethnic[2]),
    )
    melanin = float(np.clip(0.9 * ethnic[0] + 0.35 * ethnic[1] + rng.normal(0, 0.12), 0, 1))
    return Subject(
        index=index,
        name=f"subject_{index:04d}",
        shape=shape,
        pose=sample_pose(rng),
        melanin=melanin,
        look_seed=int(rng.integers(2**31)),
    )


def jitter_shape(shape: body.Shape, rng: np.random.Generator) -> body.Shape:
    """The shape an SMPL-like fit would find: every macro slider off by a little."""
    values = asdict(shape)
    return body.Shape(
        **{k: float(np.clip(v + rng.normal(0, 0.06), 0, 1)) for k, v in values.items()}
    )


def posed_body(shape: body.Shape, pose: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A shaped and posed body.

    Returns:
        (shaped [V, 3] rest-pose vertices, heads [B, 3] bone heads, posed [V, 3] vertices).
    """
    assets = body.load_assets()
    shaped = body.shaped_vertices(assets, shape)
    heads, _ = body.joint_positions(assets, shaped)
    transforms = body.bone_transforms(assets, heads, pose_rotations(heads, pose))
    return shaped, heads, body.skin(assets, shaped, transforms)


@dataclass(frozen=True)
class Camera:
    """Body yaw and the similarity that maps the turned body into the image's [-1, 1]^2."""

    yaw: np.ndarray  # [3, 3] rotation about +y
    pivot: np.ndarray  # [3] point the body turns about
    centre: np.ndarray  # [3] turned-body point that lands on `offset`
    scale: float
    offset: np.ndarray  # [3]

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """[N, 3] body points -> [N, 3] camera space (x, y in [-1, 1] inside the frame)."""
        turned = (vertices - self.pivot) @ self.yaw.T + self.pivot
        return (turned - self.centre) * self.scale + self.offset

    def directions(self, normals: np.ndarray) -> np.ndarray:
        """[N, 3] body directions (normals) -> camera space (the yaw only)."""
        return normals @ self.yaw.T


def frame_camera(posed: np.ndarray, yaw_deg: float, rng: np.random.Generator) -> Camera:
    """An orthographic framing of the turned body: it fills 80-92% of the frame, jittered."""
    assets = body.load_assets()
    used = posed[np.unique(assets.triangles)]
    pivot = used.mean(axis=0)
    yaw = body.axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(yaw_deg))
    turned = (used - pivot) @ yaw.T + pivot
    low, high = turned.min(axis=0), turned.max(axis=0)
    fill = rng.uniform(0.8, 0.92)
    scale = 2 * fill / float(np.max((high - low)[:2]))
    slack = 1 - fill
    offset = np.asarray([rng.uniform(-slack, slack) * 0.5, rng.uniform(-slack, slack) * 0.5, 0.0])
    return Camera(yaw, pivot, (low + high) / 2, scale, offset)
