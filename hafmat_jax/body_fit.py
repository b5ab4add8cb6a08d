"""Fit the vendored MakeHuman body to the person in a photo, and draw its P-Nor and DensePose.

The paper's P-Nor and DensePose guidance come from an SMPL fit and DensePose; here both come from
the body the synthetic data is made of (`hafmat_jax.body`), fitted to what `person.find_person`
sees, and drawn by the generator's own code (`hafmat_jax.body_guidance`), so a photo's guidance
maps have the dataset's encodings and conventions:

    person = find_person(photo)
    fit = fit_body(photo, person)
    maps = guidance_maps(fit)           # {"pnor", "densepose": [H, W, 3], "mask": [H, W, 1]}
    write_guidance(maps, "pred_in")     # pred_in/guidance/{pnor,densepose}.png (hafmat predict)

The model (all JAX, differentiable): an orthographic camera (scale, 2D offset, a global rotation),
MakeHuman's gender, muscle and weight sliders (age 25, an even ethnic mix; each capped to
[0.05, 0.95]), axis-angle rotations of the bones the generator poses (spine, neck, shoulders,
hips; elbows and knees as one-angle hinges about the generator's flexion axes) and linear-blend
skinning of the whole vendored rig (`pose_points`; every unposed bone follows its posed ancestor,
so the 163 bones' weights collapse exactly to 12 groups).

Residuals (each a robust Cauchy term, so a wrong keypoint or a stray mask blob cannot drag the
body): the visible keypoints in 2D (shoulders to feet, nose, eyes, ears), the 3D directions of the
limbs and of the shoulder and hip lines from mediapipe's world keypoints (they settle the depth a
2D fit cannot), the silhouette (a fixed subset of the mesh's vertices must project inside the
person's mask: a distance transform of the mask, sampled bilinearly), a coverage term (mask pixels,
spread over the whole mask, must lie near a projected vertex: the silhouette term alone would let
the body shrink), L2 priors on the pose and shape (stiffer for a limb whose far keypoint is not
seen), and hinge limits on elbows and knees. Two Levenberg-Marquardt stages
(`optimistix.least_squares`): the pose from the keypoints, then everything with the silhouette.
Keypoints that are not visible or lie outside the frame are dropped by weight, and the photo is
resampled into a fixed square grid, so every photo runs the same compiled program (one compile per
process). docs/predict.md, "Guidance from a photo", has the measurements."""

from __future__ import annotations

import functools
import math
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.ndimage
import skimage.transform

from bsdf import vec
from hafmat_jax import body, body_guidance, io, raster
from hafmat_jax.errors import InputError
from hafmat_jax.guidance import path_in_view
from hafmat_jax.person import KEYPOINT_NAMES, VISIBLE, find_person

# -------------------------------------------------------------------------------------------------
# The fitted body

POSED_BONES = (
    "spine04",
    "spine02",
    "neck01",
    "upperarm01.L",
    "upperarm01.R",
    "lowerarm01.L",
    "lowerarm01.R",
    "upperleg01.L",
    "upperleg01.R",
    "lowerleg01.L",
    "lowerleg01.R",
)
"""The bones the fit rotates: those `train.synth.subjects.pose_rotations` poses."""
_AXIS_JOINTS = ("wrist.L", "wrist.R", "foot.L", "foot.R")
"""Bone heads that, with the elbows and knees, give the hinges' flexion axes."""
FIT_AGE = 0.5
"""MakeHuman's age slider of the fitted body (25 years); not fitted."""
SLIDERS = ("gender", "muscle", "weight")
"""The fitted macro sliders, in the order of `BodyFit.sliders`."""
SLIDER_LOW, SLIDER_HIGH = 0.05, 0.95
"""Each slider is capped to this range (a tanh of the solver's unknown)."""
_NODES = {"gender": (0.0, 1.0), "muscle": (0.0, 0.5, 1.0), "weight": (0.0, 0.5, 1.0)}
"""Slider values at which MakeHuman's macro targets are exact: the body is piecewise multilinear
between them (its min / average / max interpolation), so blending the bodies shaped at these nodes
is the MakeHuman blend exactly."""

# Where each BlazePose keypoint sits on the body: ("head" | "tail", bone) places it on the rig
# (moved by that bone), ("vertex", index) on the skin. Chosen by tools/calibrate_keypoints.py on
# the train split of the validation dataset (docs/predict.md): on synthetic views of known pose,
# of the candidates within 1.5 dm of an anatomical guess (the rig's joints, the nose tip, the eyes,
# ears, heels and toes), the one whose projections lie nearest mediapipe's keypoints, left and
# right as mirror images (2.4-4.5 px mean distance at 256², 1.3-1.5 px the nose and eyes). The hips
# keep the rig's hip joint (pelvis.L's tail, the calibration's pick, is the same point). The
# surface points suit views from the front half (the synthetic views turn up to 45°).
KEYPOINT_ANCHORS: dict[str, tuple[str, int] | tuple[str, str]] = {
    "nose": ("vertex", 201),
    "left_eye": ("vertex", 7792),
    "right_eye": ("vertex", 1100),
    "left_ear": ("vertex", 7572),
    "right_ear": ("vertex", 867),
    "left_shoulder": ("vertex", 8068),
    "right_shoulder": ("vertex", 1376),
    "left_elbow": ("vertex", 9991),
    "right_elbow": ("vertex", 3323),
    "left_wrist": ("vertex", 10204),
    "right_wrist": ("vertex", 3536),
    "left_pinky": ("vertex", 10321),
    "right_pinky": ("vertex", 3653),
    "left_index": ("vertex", 9850),
    "right_index": ("vertex", 3182),
    "left_thumb": ("vertex", 9872),
    "right_thumb": ("vertex", 3204),
    "left_hip": ("head", "upperleg01.L"),
    "right_hip": ("head", "upperleg01.R"),
    "left_knee": ("head", "lowerleg01.L"),
    "right_knee": ("head", "lowerleg01.R"),
    "left_ankle": ("vertex", 11457),
    "right_ankle": ("vertex", 4839),
    "left_heel": ("tail", "lowerleg02.L"),
    "right_heel": ("tail", "lowerleg02.R"),
    "left_foot_index": ("vertex", 12435),
    "right_foot_index": ("vertex", 5838),
}
"""The fitted keypoints (the others, the eyes' corners and the mouth, are not used)."""
KEYPOINT_WEIGHTS = {
    "left_pinky": 0.3,
    "right_pinky": 0.3,
    "left_index": 0.3,
    "right_index": 0.3,
    "left_thumb": 0.3,
    "right_thumb": 0.3,
}
"""Keypoints trusted less than the others (weight 1): the hand points, as the hands do not move."""
LIMBS = (
    ("left_shoulder", "left_elbow"),
    ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"),
    ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"),
    ("right_knee", "right_ankle"),
    ("right_shoulder", "left_shoulder"),
    ("right_hip", "left_hip"),
    ("left_hip", "left_shoulder"),
    ("right_hip", "right_shoulder"),
    ("left_ankle", "left_foot_index"),
    ("right_ankle", "right_foot_index"),
)
"""Keypoint pairs whose 3D direction is fitted to mediapipe's world keypoints."""
HINGE_RANGE_DEG = {"elbow": (-5.0, 150.0), "knee": (-5.0, 150.0)}
"""Allowed flexion of the hinges; outside it a steep penalty (hyperextension a little)."""

FIT_GRID = 256
"""The fit's frame: the photo's longer side spans this many grid pixels (every photo one shape)."""
SILHOUETTE_POINTS = 1536
"""Vertices whose projections the silhouette term keeps inside the mask (a fixed subset)."""
COVERAGE_POINTS = 384
"""Outline pixels of the mask the coverage term asks a projected vertex to lie near (a fixed count,
weighted)."""
DEFAULT_STEPS = 40
"""Levenberg-Marquardt step limit of each of the two stages (pose, then silhouette)."""

# Residual scales (grid pixels, unit-vector lengths, radians) and Cauchy knees (in scale units).
KEYPOINT_SIGMA = 2.0
DIRECTION_SIGMA = 0.08
SILHOUETTE_SIGMA = 1.0
COVERAGE_SIGMA = 1.5
ROBUST_KNEE = 3.0
POSE_SIGMA = {"spine": 0.35, "neck": 0.5, "shoulder": 1.5, "elbow": 2.0, "hip": 1.2, "knee": 2.0}
HINGE_SIGMA = 0.02
SHAPE_SIGMA = 1.0
# Per-stage weights (square roots of the terms' weights): keypoints, directions, silhouette,
# coverage, pose prior, shape prior. Stage 1 poses the body on the keypoints with the shape held
# (a stiff shape prior); stage 2 adds the silhouette and frees the shape.
STAGES = (
    (1.0, 1.0, 0.0, 0.0, 1.0, 30.0),
    (0.7, 0.7, 4.0, 2.0, 1.0, 1.0),
)
# A mask pixel this far from a projected vertex (grid pixels) is where the coverage term
# starts: about the spacing of the subset's projected vertices, so a covered pixel costs nothing.
_COVERAGE_SLACK = 2.0
HIDDEN_LIMB_STIFFNESS = 9.0
"""A limb whose far keypoint is not seen keeps near the rest pose: its prior's residuals are scaled
by 1 + this (10 x) at weight 0, less as the keypoint's weight rises (`_stiffness`); else the
silhouette terms may swing a leg that is out of the frame into the picture."""
_LIMB_SHOWN_BY = {
    "shoulder": ("left_elbow", "right_elbow"),
    "elbow": ("left_wrist", "right_wrist"),
    "hip": ("left_knee", "right_knee"),
    "knee": ("left_ankle", "right_ankle"),
}
"""The keypoints (left, right) that show each limb joint's rotation."""


class BodyFit(NamedTuple):
    """The MakeHuman body fitted to one photo of H x W pixels (`fit_body`).

    Attributes:
        height: H.
        width: W.
        sliders: [3] float, MakeHuman's gender, muscle and weight sliders (`SLIDERS`).
        rotations: dict bone name (`POSED_BONES`) -> [3, 3] float64 rotation about the bone head,
            in rest-pose axes (as `body.bone_transforms` takes them).
        camera_rotation: [3, 3] float64, the posed body's (MakeHuman coordinates) rotation into
            camera axes (docs/conventions.md: x right, y up, z toward the viewer).
        scale: photo pixels per decimetre (the orthographic camera).
        offset: [2] float64, the photo pixel (x right, y down; [0, W] x [0, H] spans the frame,
            like `Person.keypoints`) where the body's origin lands.
        keypoint_error_px: [33] float, distance (photo px) of each fitted keypoint from mediapipe's;
            NaN for keypoints not fitted (not visible, outside the frame, or not used).
        num_steps: (stage 1, stage 2) solver steps.
        success: whether both stages converged or used up their steps (a normal stop here).
    """

    height: int
    width: int
    sliders: np.ndarray
    rotations: dict
    camera_rotation: np.ndarray
    scale: float
    offset: np.ndarray
    keypoint_error_px: np.ndarray
    num_steps: tuple
    success: bool

    def shape(self) -> body.Shape:
        """The fitted `body.Shape` (age `FIT_AGE`, an even ethnic mix)."""
        return body.Shape(age=FIT_AGE, **dict(zip(SLIDERS, map(float, self.sliders), strict=True)))


# -------------------------------------------------------------------------------------------------
# Differentiable pieces: rotations, shape, skinning


def rotation(w):
    """Rotation matrices of axis-angle vectors (Rodrigues), smooth through w = 0.

    Args:
        w: [..., 3] axis times angle (radians).

    Returns:
        [..., 3, 3].
    """
    t2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = t2 < 1e-8
    safe = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(safe)
    # Taylor series below 1e-4 rad: sin(t)/t and (1-cos t)/t^2 are 0/0 at t = 0.
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / safe)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*w.shape[:-1], 3, 3)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def _hinge_rotation(axis, angle):
    """Rotations by `angle` [...] radians about unit `axis` [..., 3]: [..., 3, 3]."""
    return rotation(axis * angle[..., None])


def slider_values(raw):
    """The capped sliders of the solver's unknowns: [..., 3] -> [..., 3] in [0.05, 0.95]."""
    return (SLIDER_LOW + SLIDER_HIGH) / 2 + (SLIDER_HIGH - SLIDER_LOW) / 2 * jnp.tanh(raw)


def _hat(value, nodes):
    """Weights [..., len(nodes)] of piecewise-linear interpolation of `value` [...] on `nodes`."""
    nodes = jnp.asarray(nodes, value.dtype)
    spacing = nodes[1] - nodes[0]
    return jnp.maximum(0.0, 1.0 - jnp.abs(value[..., None] - nodes) / spacing)


def node_weights(sliders):
    """Weights of the `_NODES` bodies (gender x muscle x weight, row-major) for `sliders`.

    Args:
        sliders: [3] (gender, muscle, weight) in [0, 1].

    Returns:
        [18], summing to 1.
    """
    g, m, w = (_hat(sliders[i], _NODES[name]) for i, name in enumerate(SLIDERS))
    return (g[:, None, None] * m[None, :, None] * w[None, None, :]).reshape(-1)


def pose_points(points, joints, group_weights, rotations):
    """Linear blend skinning of rest points by the `POSED_BONES` rotations.

    Each posed bone turns about its head, in rest-pose axes, after its posed ancestor (as
    `body.bone_transforms`); every other bone follows its nearest posed ancestor, so the rig's
    skin weights summed per such group (`group_weights`) give exactly `body.skin`'s result.

    Args:
        points: [P, 3] rest positions (MakeHuman coordinates).
        joints: [J, 3] rest bone heads, the first len(POSED_BONES) those of `POSED_BONES`.
        group_weights: [P, 1 + len(POSED_BONES)] skin weight of the unposed root group, then of
            each posed bone's group.
        rotations: [len(POSED_BONES), 3, 3].

    Returns:
        [P, 3] posed positions.
    """
    eye = jnp.eye(3, dtype=points.dtype)
    linear, shift = [eye], [jnp.zeros(3, points.dtype)]
    for b, parent in enumerate(_parent_groups()):
        head = joints[b]
        local_shift = head - rotations[b] @ head
        linear.append(linear[parent] @ rotations[b])
        shift.append(linear[parent] @ local_shift + shift[parent])
    blended = jnp.einsum("pg,gij->pij", group_weights, jnp.stack(linear))
    return jnp.einsum("pij,pj->pi", blended, points) + group_weights @ jnp.stack(shift)


@functools.cache
def _parent_groups() -> tuple[int, ...]:
    """For each posed bone, the group (0: unposed root, 1 + b: `POSED_BONES[b]`) of its parent."""
    assets = body.load_assets()
    groups = _bone_groups(assets)
    parents = [assets.bones[assets.bone_index(name)].parent for name in POSED_BONES]
    return tuple(int(groups[p]) if p >= 0 else 0 for p in parents)


def _bone_groups(assets) -> np.ndarray:
    """[B] the group of every rig bone: 1 + its nearest posed ancestor-or-self, 0 if none."""
    group = np.zeros(len(assets.bones), np.int64)
    for b, bone in enumerate(assets.bones):  # parents come before children
        if bone.name in POSED_BONES:
            group[b] = 1 + POSED_BONES.index(bone.name)
        elif bone.parent >= 0:
            group[b] = group[bone.parent]
    return group


@functools.cache
def vertex_groups() -> np.ndarray:
    """[V, 1 + len(POSED_BONES)] float64: every vertex's skin weights summed per `pose_points`
    group (the unposed root's, then each posed bone's), rows summing to 1."""
    assets = body.load_assets()
    groups = _bone_groups(assets)
    weights = np.zeros((len(assets.vertices), 1 + len(POSED_BONES)))
    for g in range(weights.shape[1]):
        weights[:, g] = assets.weights[:, groups == g].sum(axis=1, dtype=np.float64)
    return weights


# -------------------------------------------------------------------------------------------------
# The model's constant tables (numpy, once per process)


class _Tables(NamedTuple):
    """What the residuals need of the body, for the fit's points (silhouette subset, keypoints).

    node_points: [18, P, 3] the points on the `_NODES` bodies (P = SILHOUETTE_POINTS + 33).
    node_joints: [18, J, 3] bone heads of POSED_BONES then _AXIS_JOINTS on those bodies.
    group_weights: [P, 12] (`pose_points`).
    keypoint_used: [33] 1 for keypoints with an anchor, 0 for the others.
    keypoint_weight: [33] `KEYPOINT_WEIGHTS`.
    limbs: [L, 2] keypoint indices of `LIMBS`.
    """

    node_points: np.ndarray
    node_joints: np.ndarray
    group_weights: np.ndarray
    keypoint_used: np.ndarray
    keypoint_weight: np.ndarray
    limbs: np.ndarray


def silhouette_vertices() -> np.ndarray:
    """[SILHOUETTE_POINTS] vertex indices of the skin the silhouette term uses.

    Drawn once (fixed seed) with probability proportional to each vertex's share of the surface
    area, so the face and hands (dense in vertices) do not outweigh the torso and legs.
    """
    assets = body.load_assets()
    v, tri = assets.vertices, assets.triangles
    area = np.linalg.norm(
        np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1
    )
    vertex_area = np.bincount(tri.reshape(-1), np.repeat(area, 3), minlength=len(v))
    rng = np.random.default_rng(20261217)
    return np.sort(
        rng.choice(len(v), SILHOUETTE_POINTS, replace=False, p=vertex_area / vertex_area.sum())
    )


@functools.cache
def _tables() -> _Tables:
    assets = body.load_assets()
    groups = _bone_groups(assets)
    group_of_vertex = vertex_groups()
    chosen = silhouette_vertices()
    node_shapes = [
        body.shaped_vertices(assets, body.Shape(gender=g, age=FIT_AGE, muscle=m, weight=w))
        for g in _NODES["gender"]
        for m in _NODES["muscle"]
        for w in _NODES["weight"]
    ]
    heads_tails = [body.joint_positions(assets, shaped) for shaped in node_shapes]
    anchor_points, anchor_groups = [], []
    for name in KEYPOINT_NAMES:
        kind, where = KEYPOINT_ANCHORS.get(name, ("vertex", 0))
        if isinstance(where, int):  # ("vertex", index); the rig's anchors name a bone
            anchor_points.append([shaped[where] for shaped in node_shapes])
            anchor_groups.append(group_of_vertex[where])
        else:
            b = assets.bone_index(where)
            anchor_points.append([ends[0 if kind == "head" else 1][b] for ends in heads_tails])
            anchor_groups.append(np.eye(1 + len(POSED_BONES))[groups[b]])
    node_points = np.concatenate(
        [np.stack([shaped[chosen] for shaped in node_shapes]), np.stack(anchor_points, axis=1)],
        axis=1,
    )
    joint_index = [assets.bone_index(n) for n in POSED_BONES + _AXIS_JOINTS]
    index = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
    return _Tables(
        node_points=node_points.astype(np.float32),
        node_joints=np.stack([heads[joint_index] for heads, _ in heads_tails]).astype(np.float32),
        group_weights=np.concatenate([group_of_vertex[chosen], np.stack(anchor_groups)]).astype(
            np.float32
        ),
        keypoint_used=np.asarray([n in KEYPOINT_ANCHORS for n in KEYPOINT_NAMES], np.float32),
        keypoint_weight=np.asarray(
            [KEYPOINT_WEIGHTS.get(n, 1.0) for n in KEYPOINT_NAMES], np.float32
        ),
        limbs=np.asarray([[index[a], index[b]] for a, b in LIMBS], np.int32),
    )


# -------------------------------------------------------------------------------------------------
# Residuals


def bone_rotations(params, joints):
    """The [11, 3, 3] `POSED_BONES` rotations of the solver's pose unknowns.

    Args:
        params: dict with "spine", "neck" [3], "shoulder", "hip" [2, 3] (left, right) axis-angles
            and "elbow", "knee" [2] hinge angles (radians; positive bends the limb).
        joints: [J, 3] rest heads of POSED_BONES then _AXIS_JOINTS (the hinge axes follow
            the shape).

    Returns:
        [11, 3, 3] in POSED_BONES order.
    """
    head = dict(zip(POSED_BONES + _AXIS_JOINTS, joints, strict=True))
    forward = jnp.asarray([0.0, 0.0, 1.0], joints.dtype)
    half_spine = rotation(params["spine"] / 2)  # split over two vertebrae, as the generator does
    rotations = {"spine04": half_spine, "spine02": half_spine, "neck01": rotation(params["neck"])}
    for i, side in enumerate(("L", "R")):
        fore = head[f"wrist.{side}"] - head[f"lowerarm01.{side}"]
        shin = head[f"foot.{side}"] - head[f"lowerleg01.{side}"]
        # The generator's flexion axes (train.synth.subjects.pose_rotations): bone x forward.
        elbow_axis = vec.safe_normalize(jnp.cross(fore, forward))
        knee_axis = vec.safe_normalize(jnp.cross(shin, -forward))
        rotations[f"upperarm01.{side}"] = rotation(params["shoulder"][i])
        rotations[f"lowerarm01.{side}"] = _hinge_rotation(elbow_axis, params["elbow"][i])
        rotations[f"upperleg01.{side}"] = rotation(params["hip"][i])
        rotations[f"lowerleg01.{side}"] = _hinge_rotation(knee_axis, params["knee"][i])
    return jnp.stack([rotations[name] for name in POSED_BONES])


def robust(r, knee=ROBUST_KNEE):
    """Cauchy-weighted residual vectors: r * sqrt(rho(|r|^2) / |r|^2), rho(s) = k^2 log(1 + s/k^2).

    Least squares on the result minimises the Cauchy loss of |r|: quadratic near 0, logarithmic
    far out, so an outlier's pull fades. Smooth (and NaN-free) at r = 0.

    Args:
        r: [..., D] residual vectors, in units of their scale.
        knee: where the loss turns from quadratic to logarithmic.

    Returns:
        [..., D].
    """
    x = jnp.sum(r * r, axis=-1, keepdims=True) / knee**2
    small = x < 1e-6
    safe = jnp.where(small, 1.0, x)
    ratio = jnp.where(small, 1.0 - x / 2, jnp.log1p(safe) / safe)
    return r * jnp.sqrt(ratio)


def fitted_points(params, data):
    """The fit's points in the fit's frame and in camera axes.

    Args:
        params: the solver's unknowns (`_initial_params`).
        data: the photo's arrays (`_photo_data`).

    Returns:
        (grid [P, 2] grid-pixel coordinates (x right, y down), camera [P, 3] camera-axis
        positions in decimetres: SILHOUETTE_POINTS skin vertices, then the 33 keypoint anchors).
    """
    tables = _tables()
    weights = node_weights(slider_values(params["shape"]))
    points = jnp.einsum("n,npc->pc", weights, tables.node_points)
    joints = jnp.einsum("n,njc->jc", weights, tables.node_joints)
    posed = pose_points(points, joints, tables.group_weights, bone_rotations(params, joints))
    camera = posed @ rotation(params["global"]).T
    scale = data["scale"] * jnp.exp(params["camera"][0])
    offset = data["offset"] + FIT_GRID / 10 * params["camera"][1:]
    grid = scale * camera[:, :2] * jnp.asarray([1.0, -1.0]) + offset
    return grid, camera


@jax.jit
def _summary(params, data):
    """What a fit's unknowns give (one compiled call, not dozens of eager ops).

    Returns:
        dict: "grid" [P, 2] and "camera" [P, 3] (`fitted_points`), "rotations" [11, 3, 3]
        (`bone_rotations`), "global" [3, 3] the camera rotation, "sliders" [3].
    """
    sliders = slider_values(params["shape"])
    joints = jnp.einsum("n,njc->jc", node_weights(sliders), _tables().node_joints)
    grid, camera = fitted_points(params, data)
    return {
        "grid": grid,
        "camera": camera,
        "rotations": bone_rotations(params, joints),
        "global": rotation(params["global"]),
        "sliders": sliders,
    }


def _sample(image, grid):
    """Bilinear lookup of an [S + 2, S + 2] grid image (a ring of padding) at [N, 2] (x, y)."""
    rows, columns = grid[:, 1] + 0.5, grid[:, 0] + 0.5  # pixel centres at j + 0.5, padding 1
    return jax.scipy.ndimage.map_coordinates(image, [rows, columns], order=1, mode="nearest")


def residuals(params, args):
    """The fit's residual vector (see the module doc): keypoints, directions, silhouette,
    coverage, priors, hinge limits.

    Args:
        params: dict of the solver's unknowns (`_initial_params`).
        args: (data, stage): the photo's arrays (`_photo_data`) and [6] stage weights (`STAGES`).

    Returns:
        [R] residuals (R fixed: every photo has the same shapes).
    """
    data, stage = args
    tables = _tables()
    grid, camera = fitted_points(params, data)
    anchors, anchors_3d = grid[SILHOUETTE_POINTS:], camera[SILHOUETTE_POINTS:]
    keypoint = robust((anchors - data["keypoints"]) / KEYPOINT_SIGMA)
    keypoint = keypoint * jnp.sqrt(data["keypoint_weight"])[:, None]
    a, b = tables.limbs[:, 0], tables.limbs[:, 1]
    direction = vec.safe_normalize(anchors_3d[b] - anchors_3d[a]) - data["directions"]
    direction = robust(direction / DIRECTION_SIGMA) * jnp.sqrt(data["direction_weight"])[:, None]
    # The distance is to the nearest mask pixel's centre; the mask reaches half a pixel further.
    beyond = jnp.maximum(_sample(data["distance"], grid[:SILHOUETTE_POINTS]) - 0.5, 0.0)
    outside = beyond[:, None] / SILHOUETTE_SIGMA
    silhouette = robust(outside) / math.sqrt(SILHOUETTE_POINTS / 100)
    # Coverage: each sampled mask pixel's distance to the nearest projected vertex. Which vertex
    # is nearest is found without derivatives (the same value and gradient as a min, almost
    # everywhere), so the Jacobian's tangents only flow through one vertex per pixel.
    vertices = grid[:SILHOUETTE_POINTS]
    gap = jax.lax.stop_gradient(data["mask_pixels"][:, None, :] - vertices[None])
    nearest = vertices[jnp.argmin(jnp.sum(gap * gap, axis=-1), axis=1)]
    distance = vec.safe_sqrt(jnp.sum((data["mask_pixels"] - nearest) ** 2, axis=-1))
    uncovered = jnp.maximum(distance - _COVERAGE_SLACK, 0.0)[:, None] / COVERAGE_SIGMA
    coverage = robust(uncovered) * jnp.sqrt(data["mask_weight"])[:, None]
    pose = [
        (params[name] * data["stiffness"][name]).reshape(-1) / sigma
        for name, sigma in POSE_SIGMA.items()
    ]
    hinges = []
    for name in ("elbow", "knee"):
        low, high = (math.radians(d) for d in HINGE_RANGE_DEG[name])
        angle = params[name]
        hinges += [jnp.maximum(low - angle, 0.0), jnp.maximum(angle - high, 0.0)]
    terms = (
        keypoint.reshape(-1) * stage[0],
        direction.reshape(-1) * stage[1],
        silhouette.reshape(-1) * stage[2],
        coverage.reshape(-1) * stage[3],
        jnp.concatenate(pose) * stage[4],
        jnp.concatenate(hinges) / HINGE_SIGMA,
        params["shape"] / SHAPE_SIGMA * stage[5],
    )
    return jnp.concatenate(terms)


# -------------------------------------------------------------------------------------------------
# The photo's data and the start


def _frame(height, width):
    """Photo pixels per fit-grid pixel, and the grid size (columns, rows) the photo fills."""
    per_grid = max(height, width) / FIT_GRID
    return per_grid, (width / per_grid, height / per_grid)


def _keypoint_weights(person, height, width):
    """[33] weights: 0 for unused, not visible (visibility <= VISIBLE) or out-of-frame points."""
    tables = _tables()
    x, y = person.keypoints[:, 0], person.keypoints[:, 1]
    inside = (x >= 0) & (x <= width) & (y >= 0) & (y <= height)
    # Full weight from visibility 0.8 up, fading to 0 at VISIBLE: no step at the threshold.
    seen = np.clip((person.visibility - VISIBLE) / 0.3, 0.0, 1.0)
    return (seen * inside * tables.keypoint_used * tables.keypoint_weight).astype(np.float32)


def _mask_grid(mask, height, width):
    """The person mask resampled into the fit's grid: [S + 2, S + 2] bool, True = may hold body.

    Outside the photo counts as allowed (a body may leave the frame); a ring of padding around
    the grid keeps lookups beyond it at 0 distance.
    """
    _, (columns, rows) = _frame(height, width)
    rows, columns = max(1, round(rows)), max(1, round(columns))
    small = (
        skimage.transform.resize(
            np.asarray(mask, np.float32), (rows, columns), order=1, anti_aliasing=True
        )
        > 0.5
    )
    allowed = np.ones((FIT_GRID + 2, FIT_GRID + 2), bool)
    allowed[1 : rows + 1, 1 : columns + 1] = small
    return allowed, small


def _photo_data(person, height, width):
    """The arrays the residuals read, at fixed shapes, in grid pixels (see `residuals`)."""
    tables = _tables()
    per_grid, _ = _frame(height, width)
    weight = _keypoint_weights(person, height, width)
    allowed, small = _mask_grid(person.mask, height, width)
    distance = scipy.ndimage.distance_transform_edt(~allowed).astype(np.float32)
    # The world keypoints in camera axes (mediapipe's y is down and z away from the camera).
    world = np.asarray(person.world, np.float64) * np.asarray([1.0, -1.0, -1.0])
    a, b = tables.limbs[:, 0], tables.limbs[:, 1]
    span = world[b] - world[a]
    length = np.linalg.norm(span, axis=1, keepdims=True)
    directions = np.where(length > 1e-9, span / np.maximum(length, 1e-9), 0.0)
    direction_weight = np.minimum(weight[a], weight[b]) * (length[:, 0] > 1e-9)
    # Coverage targets: COVERAGE_POINTS mask pixels on a fixed lattice over the whole mask. (Its
    # outline alone scored better on synthetic views, but on a photo whose mask holds an object
    # -- the astronaut's helmet -- it pulled the body onto the object: face keypoints 60 px off
    # instead of 9 at 512 px.)
    rows, columns = np.nonzero(small)
    pick = np.linspace(0, len(rows) - 1, COVERAGE_POINTS).round().astype(np.int64)
    mask_pixels = np.stack([columns[pick] + 0.5, rows[pick] + 0.5], axis=1)
    return {
        "keypoints": (np.asarray(person.keypoints, np.float64) / per_grid).astype(np.float32),
        "keypoint_weight": weight,
        "directions": directions.astype(np.float32),
        "direction_weight": direction_weight.astype(np.float32),
        "distance": distance,
        "mask_pixels": mask_pixels.astype(np.float32),
        "mask_weight": np.full(COVERAGE_POINTS, 1.0 / math.sqrt(COVERAGE_POINTS / 100), np.float32),
        "stiffness": _stiffness(weight),
        "scale": np.float32(1.0),
        "offset": np.zeros(2, np.float32),
    }


def _stiffness(weight):
    """Per pose unknown, how much stiffer its prior is: 1, up to 1 + HIDDEN_LIMB_STIFFNESS for a
    limb whose far keypoint has weight 0 (`_LIMB_SHOWN_BY`). Dict of float32 arrays."""
    index = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
    out = {name: np.ones(np.shape(value), np.float32) for name, value in _zero_params().items()}
    for joint, shown_by in _LIMB_SHOWN_BY.items():
        seen = np.asarray([weight[index[name]] for name in shown_by], np.float32)
        hidden = 1.0 + HIDDEN_LIMB_STIFFNESS * (1.0 - seen)
        out[joint] = (out[joint].T * hidden).T  # rows are (left, right)
    return {name: out[name] for name in POSE_SIGMA}


def _zero_params():
    """The solver's unknowns at the rest pose, average shape, identity camera."""
    zeros = functools.partial(np.zeros, dtype=np.float32)
    return {
        "camera": zeros(3),
        "global": zeros(3),
        "spine": zeros(3),
        "neck": zeros(3),
        "shoulder": zeros((2, 3)),
        "elbow": zeros(2),
        "hip": zeros((2, 3)),
        "knee": zeros(2),
        "shape": zeros(3),
    }


def _kabsch(source, target, weight):
    """The rotation R (det +1) minimising sum w |R (s - s0) - (t - t0)|^2: [3, 3]."""
    w = weight / weight.sum()
    s = source - w @ source
    t = target - w @ target
    u, _, vt = np.linalg.svd((t * w[:, None]).T @ s)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _axis_angle(matrix):
    """The axis-angle vector [3] of a rotation matrix [3, 3] (angles below pi)."""
    angle = math.acos(float(np.clip((np.trace(matrix) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.asarray(
        [matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]]
    ) / (2 * math.sin(angle))
    return axis * angle


_TORSO = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")
_FRAMING = ("nose", "left_eye", "right_eye", "left_ear", "right_ear", *_TORSO)


def _start(data, person):
    """A start for the solver: the torso turned as mediapipe's 3D keypoints say, and the
    orthographic scale and offset that put the rest body's face and torso on the 2D keypoints.

    Returns:
        (params, data with "scale" and "offset" set).
    """
    index = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
    params = _zero_params()
    anchors_3d = np.asarray(_summary(params, data)["camera"], np.float64)[SILHOUETTE_POINTS:]
    weight = np.asarray(data["keypoint_weight"], np.float64)
    torso = [index[n] for n in _TORSO]
    world = np.asarray(person.world, np.float64) * np.asarray([1.0, -1.0, -1.0])
    # The world keypoints of the torso exist even where hidden: weight them softly.
    turn = _kabsch(anchors_3d[torso], world[torso], 0.2 + np.asarray(person.visibility)[torso])
    params["global"] = _axis_angle(turn).astype(np.float32)
    turned = anchors_3d @ turn.T
    chosen = [index[n] for n in _FRAMING]
    w = weight[chosen]
    if w.sum() < 1e-6:  # no face or torso point in view: fall back to every fitted keypoint
        chosen, w = list(range(len(KEYPOINT_NAMES))), weight
    source = turned[chosen, :2] * np.asarray([1.0, -1.0])
    target = np.asarray(data["keypoints"], np.float64)[chosen]
    w = w / max(w.sum(), 1e-12)
    s_mean, t_mean = w @ source, w @ target
    spread = w @ np.sum((source - s_mean) ** 2, axis=1)
    scale = float(w @ np.sum((source - s_mean) * (target - t_mean), axis=1)) / max(spread, 1e-9)
    if not np.isfinite(scale) or scale <= 0:  # degenerate keypoints: the body fills the frame
        scale = FIT_GRID * 0.8 / 16.7
    data = dict(data, scale=np.float32(scale), offset=(t_mean - scale * s_mean).astype(np.float32))
    return params, data


# -------------------------------------------------------------------------------------------------
# The solve (one compiled program for every photo)


@functools.partial(jax.jit, static_argnames=("steps",))
def solve_stage(params, data, weights, steps):
    """One Levenberg-Marquardt stage of the fit (both stages run this one compiled program).

    Args:
        params: the solver's unknowns (`_zero_params` shapes).
        data: the photo's arrays (`_photo_data`, after `_start`).
        weights: [6] float32, a row of `STAGES`.
        steps: the step limit (static: each new value compiles anew).

    Returns:
        (params, optimistix RESULTS, steps taken).
    """
    solver = optx.LevenbergMarquardt(rtol=1e-4, atol=1e-4)
    sol = optx.least_squares(
        residuals, solver, params, (data, weights), max_steps=steps, throw=False
    )
    return sol.value, sol.result, sol.stats["num_steps"]


def _check_person(person, height, width):
    """One-line InputErrors for a `person` that is not a `find_person` result of this photo."""
    shapes = {"keypoints": (33, 2), "visibility": (33,), "world": (33, 3)}
    for field, shape in shapes.items():
        value = np.asarray(getattr(person, field, None))
        if value.shape != shape or not np.all(np.isfinite(value)):
            raise InputError(
                f"person.{field}: expected finite {list(shape)} values "
                f"(a find_person result), got shape {list(value.shape)}"
            )
    mask = np.asarray(person.mask)
    if mask.shape != (height, width):
        raise InputError(
            f"person.mask: expected the photo's size {height} x {width}, got shape "
            f"{list(mask.shape)}"
        )
    if not (mask > 0.5).any():
        raise InputError("person.mask: empty (no pixel above 0.5)")


def fit_body(image, person=None, *, name="image", steps=DEFAULT_STEPS):
    """Fit the MakeHuman body to the person in a photo (see the module doc).

    Args:
        image: [H, W] or [H, W, C] photo (what `find_person` takes); only its size is used when
            `person` is given.
        person: `find_person(image)`'s result; found here when None.
        name: what error messages call the image.
        steps: the Levenberg-Marquardt step limit of each stage (a new value compiles anew).

    Returns:
        `BodyFit`.

    Raises:
        InputError: a bad image, no usable person (`find_person`'s errors), a `person` of
            another size or shape, or bad `steps`.
    """
    if person is None:
        person = find_person(image, name=name)
    shape = np.shape(image)
    if len(shape) not in (2, 3) or min(shape[:2]) < 1:
        raise InputError(f"{name}: expected an [H, W] or [H, W, C] image, got shape {list(shape)}")
    height, width = int(shape[0]), int(shape[1])
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 1:
        raise InputError(f"steps: expected a positive integer, got {steps!r}")
    _check_person(person, height, width)
    data = _photo_data(person, height, width)
    params, data = _start(data, person)
    results, counts = [], []
    for weights in STAGES:
        params, result, count = solve_stage(
            params, data, jnp.asarray(weights, jnp.float32), int(steps)
        )
        # Plain float32 arrays again: the solver hands back weakly typed leaves, which would make
        # the next stage a second program.
        params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
        results.append(result)
        counts.append(int(count))
    solved = params
    summary = jax.tree.map(lambda x: np.asarray(x, np.float64), _summary(solved, data))
    per_grid, _ = _frame(height, width)
    error = np.linalg.norm(summary["grid"][SILHOUETTE_POINTS:] - data["keypoints"], axis=1)
    error = np.where(data["keypoint_weight"] > 0, error * per_grid, np.nan)
    normal_stops = (optx.RESULTS.successful, optx.RESULTS.nonlinear_max_steps_reached)
    return BodyFit(
        height=height,
        width=width,
        sliders=summary["sliders"],
        rotations=dict(zip(POSED_BONES, summary["rotations"], strict=True)),
        camera_rotation=summary["global"],
        scale=float(data["scale"] * np.exp(solved["camera"][0])) * per_grid,
        offset=(np.asarray(data["offset"], np.float64) + FIT_GRID / 10 * solved["camera"][1:])
        * per_grid,
        keypoint_error_px=error.astype(np.float64),
        num_steps=tuple(counts),
        success=all(bool(any(r == s for s in normal_stops)) for r in results),
    )


# -------------------------------------------------------------------------------------------------
# The fitted body's guidance maps (the generator's code)


def posed_vertices(fit: BodyFit):
    """The whole fitted mesh in camera space, posed by `body`'s numpy skinning (the generator's).

    Args:
        fit: `fit_body`'s result.

    Returns:
        (points [V, 3]: x, y span the H x W frame as [-1, 1]^2 (docs/conventions.md,
        `raster.rasterize`), z toward the viewer; normals [V, 3]: camera-space unit vertex normals).
    """
    assets = body.load_assets()
    shaped = body.shaped_vertices(assets, fit.shape())
    heads, _ = body.joint_positions(assets, shaped)
    posed = body.skin(assets, shaped, body.bone_transforms(assets, heads, fit.rotations))
    camera = posed @ fit.camera_rotation.T
    normals = body.vertex_normals(posed, assets.triangles) @ fit.camera_rotation.T
    pixel_x = fit.scale * camera[:, 0] + fit.offset[0]
    pixel_y = -fit.scale * camera[:, 1] + fit.offset[1]
    # Photo pixels to the [-1, 1]^2 frame: the frame's edges are 0 and W (H), as for keypoints.
    points = np.stack(
        [
            2 * pixel_x / fit.width - 1,
            1 - 2 * pixel_y / fit.height,
            camera[:, 2] * fit.scale / max(fit.width, fit.height),
        ],
        axis=1,
    )
    return points, normals


def _output_size(fit, size):
    """(H, W) of the maps: the photo's, an int's longer side (aspect kept), or an (H, W) pair."""
    if size is None:
        return fit.height, fit.width
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool) and size >= 1:
        ratio = int(size) / max(fit.height, fit.width)
        return max(1, round(fit.height * ratio)), max(1, round(fit.width * ratio))
    pair = tuple(size) if isinstance(size, (tuple, list)) else ()
    if len(pair) != 2 or not all(isinstance(s, (int, np.integer)) and s >= 1 for s in pair):
        raise InputError(f"size: expected None, a positive int or (height, width), got {size!r}")
    return int(pair[0]), int(pair[1])


def guidance_maps(fit: BodyFit, size=None) -> dict[str, np.ndarray]:
    """P-Nor and DensePose of the fitted body, drawn as the generator draws a view's.

    Args:
        fit: `fit_body`'s result.
        size: None (the photo's H x W), an int (the longer side; the photo's aspect ratio is
            kept) or (H, W). The dataset's guidance is `size` x `size` of a square photo.

    Returns:
        {"pnor": [H, W, 3] stored normals `(n + 1) / 2`, 0 outside the fitted body; "densepose":
        [H, W, 3] (I / 24, U, V), 0 outside it; "mask": [H, W, 1] float32 {0, 1}, the fitted
        body's silhouette} (float64 / float32 in [0, 1], as `train.synth.view.make_view`'s).
    """
    height, width = _output_size(fit, size)
    points, normals = posed_vertices(fit)
    fragments = raster.rasterize(points, body.load_assets().triangles, height, width)
    return {
        "pnor": body_guidance.pnor_map(points, normals, height, width),
        "densepose": body_guidance.densepose_map(fragments),
        "mask": (fragments.triangle >= 0)[..., None].astype(np.float32),
    }


def write_guidance(maps: dict, folder) -> list[pathlib.Path]:
    """Write `guidance_maps`' P-Nor and DensePose as a dataset view stores them.

    Args:
        maps: `guidance_maps`' result.
        folder: the folder `hafmat predict --guidance` reads: the files go to
            `folder/guidance/pnor.png` and `folder/guidance/densepose.png` (8-bit RGB).

    Returns:
        The paths written.
    """
    folder = pathlib.Path(folder)
    written = []
    for name in ("pnor", "densepose"):
        path = folder / path_in_view(name)
        io.write_png(path, maps[name])
        written.append(path)
    return written
