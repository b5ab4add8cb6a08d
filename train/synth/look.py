"""What a synthetic subject wears: skin tone, clothes and where they end (docs/data.md).

Material classes: skin, eye, top, trousers, shoes (CLASSES). Which garment covers a point is decided
from per-vertex "limb coordinates" (`vertex_fields`: 0 at the shoulder / hip, 1 at the elbow /
knee, 2 at the wrist / ankle), so sleeve and trouser lengths are per-subject thresholds with clean,
curved boundaries. A garment's pattern is drawn here and painted by `maps.material_maps`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hafmat_jax import body, io

CLASSES = ("skin", "eye", "top", "trousers", "shoes")
REGIONS = ("torso", "head", "arm", "leg")
PATTERNS = ("plain", "stripes", "checks", "denim", "knit")

# Linear skin albedo at the two ends of the melanin axis (measured skin reflectance is roughly
# 0.55/0.38/0.30 for light and 0.12/0.07/0.05 for dark skin in linear sRGB).
LIGHT_SKIN = np.asarray([0.56, 0.39, 0.31])
DARK_SKIN = np.asarray([0.11, 0.065, 0.045])


@dataclass(frozen=True)
class Garment:
    """One piece of clothing: colours (linear), pattern, and its reflectance."""

    colour: np.ndarray  # [3] linear albedo
    second: np.ndarray  # [3] linear albedo of the pattern's second colour
    pattern: str  # one of PATTERNS
    period: float  # pattern period in decimetres of the rest-pose body
    bump: float  # height of the bump field, in camera units per unit pattern height
    roughness: float
    specular: float


@dataclass(frozen=True)
class Look:
    """The appearance of one subject: skin, where the clothes end, and the three garments."""

    skin: np.ndarray  # [3] linear albedo
    skin_roughness: float
    skin_specular: float
    skin_sss: float
    sleeve: float  # the top covers arm coordinates below this (0 sleeveless .. 2 long sleeves)
    trouser: float  # trousers cover leg coordinates below this (0.6 shorts .. 2 long)
    waist: float  # rest-pose height (dm) where the top meets the trousers
    neckline: float  # rest-pose height (dm) above which the top leaves the skin bare
    top: Garment
    trousers: Garment
    shoes: Garment
    noise: np.ndarray  # [8, 5] random plane waves (direction 3, frequency, phase) for variation


def _random_colour(rng: np.random.Generator, dark: bool = False) -> np.ndarray:
    """A linear albedo drawn from a clothing-like palette (desaturated, sometimes vivid)."""
    hue = rng.uniform(0, 1)
    saturation = rng.uniform(0.0, 0.8) if not dark else rng.uniform(0.0, 0.3)
    value = rng.uniform(0.08, 0.75) if not dark else rng.uniform(0.03, 0.2)
    rgb = np.clip(np.abs(np.mod(hue * 6 + np.asarray([0, 4, 2]), 6) - 3) - 1, 0, 1)
    return io.decode_albedo(value * (1 - saturation + saturation * rgb)).astype(np.float64)


PATTERN_PERIODS = {  # decimetres of the rest-pose body: (low, high)
    "plain": (1.0, 1.0),
    "stripes": (0.3, 1.2),
    "checks": (0.4, 1.2),
    "denim": (0.12, 0.25),
    "knit": (0.12, 0.3),
}
PATTERN_BUMPS = {"plain": 0.004, "stripes": 0.002, "checks": 0.002, "denim": 0.003, "knit": 0.006}


def _garment(rng: np.random.Generator, kind: str) -> Garment:
    """A random garment of `kind` ("top", "trousers" or "shoes")."""
    if kind == "shoes":
        colour = _random_colour(rng, dark=rng.uniform() < 0.6)
        roughness, specular = rng.uniform(0.3, 0.7), rng.uniform(0.06, 0.25)
        return Garment(colour, colour * 0.8, "plain", 0.3, 0.002, roughness, specular)
    weights = [0.35, 0.2, 0.15, 0.15, 0.15] if kind == "trousers" else [0.35, 0.2, 0.15, 0.05, 0.25]
    pattern = str(rng.choice(PATTERNS, p=weights))
    colour = _random_colour(rng)
    if pattern in ("stripes", "checks"):
        second = _random_colour(rng)
    else:
        second = colour * rng.uniform(0.6, 0.9)
    period = rng.uniform(*PATTERN_PERIODS[pattern])
    bump = PATTERN_BUMPS[pattern] * rng.uniform(0.6, 1.4)
    roughness, specular = rng.uniform(0.65, 0.95), rng.uniform(0.02, 0.08)
    return Garment(colour, second, pattern, period, bump, roughness, specular)


def sample_look(rng: np.random.Generator, melanin: float, heights: dict[str, float]) -> Look:
    """Draw one subject's appearance.

    Args:
        rng: numpy random generator.
        melanin: 0 light .. 1 dark skin.
        heights: rest-pose heights (dm) of "hip" (pelvis), "chest" (top of the spine) and "neck"
            (neck base) of this subject.

    Returns:
        Look.
    """
    skin = (LIGHT_SKIN + (DARK_SKIN - LIGHT_SKIN) * melanin) * rng.uniform(0.92, 1.08, 3)
    directions = rng.normal(size=(8, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    noise = np.concatenate(
        [directions, rng.uniform(1.0, 6.0, (8, 1)), rng.uniform(0, 2 * np.pi, (8, 1))], axis=1
    )
    return Look(
        skin=skin,
        skin_roughness=rng.uniform(0.4, 0.65),
        skin_specular=rng.uniform(0.04, 0.14),
        skin_sss=rng.uniform(0.55, 0.9),
        sleeve=float(rng.choice([-0.05, 0.35, 0.6, 1.9])),
        trouser=float(rng.choice([0.55, 0.8, 1.5, 1.96], p=[0.2, 0.15, 0.15, 0.5])),
        waist=heights["hip"] + rng.uniform(0.3, 0.9),
        neckline=heights["neck"] - rng.uniform(0.1, 0.9),
        top=_garment(rng, "top"),
        trousers=_garment(rng, "trousers"),
        shoes=_garment(rng, "shoes"),
        noise=noise,
    )


# -------------------------------------------------------------------------------------------------
# Per-vertex fields of a shaped (rest-pose) subject


def _chain_coordinate(points: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Position along a 3-joint chain: t in [0, 1] on the first segment, 1 + t on the second.

    Args:
        points: [N, 3].
        joints: [3, 3] the chain's joints (e.g. shoulder, elbow, wrist).

    Returns:
        [N] coordinate in [0, 2] (beyond the last joint it keeps growing with the distance).
    """

    def along(k: int) -> tuple[np.ndarray, np.ndarray]:
        """(coordinate, distance) [N] each, on segment k of the chain."""
        start, end = joints[k], joints[k + 1]
        axis = end - start
        length2 = float(axis @ axis)
        t = (points - start) @ axis / length2
        distance = np.linalg.norm(points - (start + np.clip(t, 0, 1)[:, None] * axis), axis=1)
        return k + np.clip(t, 0, 1 if k == 0 else None), distance

    # Each point takes the coordinate of the segment it lies closer to.
    first, first_distance = along(0)
    second, second_distance = along(1)
    return np.where(second_distance < first_distance, second, first)


def vertex_fields(assets: body.BodyAssets, shaped: np.ndarray, heads: np.ndarray) -> dict:
    """Per-vertex fields used to place clothes: region one-hot, arm and leg coordinates.

    Args:
        assets: the loaded body assets.
        shaped: [V, 3] rest-pose (shaped, unposed) positions.
        heads: [B, 3] bone heads on the shaped mesh.

    Returns:
        dict with "region" [V, 4] (REGIONS one-hot), "arm" [V], "leg" [V] (limb coordinate, -1 off
        the limb), "rest" [V, 3].
    """
    part_names = np.asarray(body.COARSE_PARTS)[assets.vertex_part]
    region = np.zeros((len(shaped), len(REGIONS)))
    arm = np.full(len(shaped), -1.0)
    leg = np.full(len(shaped), -1.0)
    region[part_names == "torso", 0] = 1
    region[part_names == "head", 1] = 1
    for side in ("L", "R"):
        arm_parts = np.isin(part_names, [f"upperarm.{side}", f"lowerarm.{side}", f"hand.{side}"])
        leg_parts = np.isin(part_names, [f"upperleg.{side}", f"lowerleg.{side}", f"foot.{side}"])
        region[arm_parts, 2] = 1
        region[leg_parts, 3] = 1
        arm_joints = heads[
            [assets.bone_index(f"{b}.{side}") for b in ("upperarm01", "lowerarm01", "wrist")]
        ]
        leg_joints = heads[
            [assets.bone_index(f"{b}.{side}") for b in ("upperleg01", "lowerleg01", "foot")]
        ]
        arm[arm_parts] = _chain_coordinate(shaped[arm_parts], arm_joints)
        leg[leg_parts] = _chain_coordinate(shaped[leg_parts], leg_joints)
        # Hands and feet sit past the chain's end whatever their distance to it.
        arm[part_names == f"hand.{side}"] = np.maximum(arm[part_names == f"hand.{side}"], 2.05)
        leg[part_names == f"foot.{side}"] = np.maximum(leg[part_names == f"foot.{side}"], 2.05)
    return {"region": region, "arm": arm, "leg": leg, "rest": shaped}
