"""The vendored MakeHuman body (docs/data.md): mesh, macro targets, rig and skinning.

The synthetic-data generator (`train.synth`) poses it for every subject and the body fit of a photo
(`hafmat_jax.body_fit`) fits it, so both see one body. Everything here is numpy (the fit has its
own differentiable JAX skinning, checked against `skin`); the loaded assets are cached per process.
Coordinates are those of MakeHuman's `base.obj` (decimetres, y up, the body faces +z, +x is the
body's left side), which are already docs/conventions.md camera space for a body facing the camera.

What is kept of the base mesh: the skin surface (vertex group `body`) and the two eyeballs
(`helper-l-eye`, `helper-r-eye`) so the eye sockets are not holes. The other helpers (tights, skirt,
hair, teeth, tongue, eyelashes, genital proxy) and the joint cubes are dropped from the surface; the
joint cubes are still morphed because the rig places its joints at their centres.
"""

from __future__ import annotations

import functools
import gzip
import json
import pathlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse

ASSETS = pathlib.Path(__file__).resolve().parents[1] / "assets" / "body"
MAKEHUMAN = ASSETS / "makehuman"
KEPT_GROUPS = ("body", "helper-l-eye", "helper-r-eye")
EYE_GROUPS = ("helper-l-eye", "helper-r-eye")

# DensePose-style parts (1..24; 0 = background). Each coarse part is split front/back (arms, legs,
# torso) or right/left (head) like DensePose's 24 charts. Sides are the body's own left/right.
COARSE_PARTS = (
    "torso",
    "hand.R",
    "hand.L",
    "foot.L",
    "foot.R",
    "upperleg.R",
    "upperleg.L",
    "lowerleg.R",
    "lowerleg.L",
    "upperarm.L",
    "upperarm.R",
    "lowerarm.L",
    "lowerarm.R",
    "head",
)
# DensePose indices (back, front) of each coarse part, in COARSE_PARTS order.
DENSEPOSE_INDEX = {
    "torso": (1, 2),
    "hand.R": (3, 3),
    "hand.L": (4, 4),
    "foot.L": (5, 5),
    "foot.R": (6, 6),
    "upperleg.R": (7, 9),
    "upperleg.L": (8, 10),
    "lowerleg.R": (11, 13),
    "lowerleg.L": (12, 14),
    "upperarm.L": (15, 17),
    "upperarm.R": (16, 18),
    "lowerarm.L": (19, 21),
    "lowerarm.R": (20, 22),
    "head": (23, 24),  # head: (right half, left half)
}


@dataclass(frozen=True)
class Bone:
    """One rig bone: its parent's index (-1 for the root) and how the head is placed on the mesh."""

    name: str
    parent: int
    head_vertices: np.ndarray  # [k] vertex indices whose mean is the bone head
    tail_vertices: np.ndarray  # [k] vertex indices whose mean is the bone tail


@dataclass(frozen=True)
class BodyAssets:
    """The loaded MakeHuman assets, shared by every subject.

    Attributes:
        vertices: [V, 3] base-mesh positions (all vertices, helpers included; decimetres).
        triangles: [F, 3] vertex indices of the kept surface (quads split in two).
        triangle_uv: [F, 3, 2] texture coordinates of each triangle corner.
        triangle_is_eye: [F] bool, the triangle belongs to an eyeball.
        targets: dict name -> [V, 3] float32 offsets of the macro targets.
        bones: tuple of Bone, parents before children.
        weights: [V, B] float32 skin weights, rows summing to 1.
        vertex_part: [V] index into COARSE_PARTS of each vertex (largest skin weight).
        skin_matrix: the weights as a float64 sparse matrix (most entries are 0), for skinning.
        joint_matrix: [2B, V] sparse averaging matrix: rows 0..B-1 give the bone heads, B..2B-1
            the tails, as means of the vertices each rig strategy names.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_uv: np.ndarray
    triangle_is_eye: np.ndarray
    targets: dict
    bones: tuple
    weights: np.ndarray
    vertex_part: np.ndarray
    skin_matrix: scipy.sparse.csr_matrix
    joint_matrix: scipy.sparse.csr_matrix

    def bone_index(self, name: str) -> int:
        """Index of the bone called `name`."""
        return next(i for i, b in enumerate(self.bones) if b.name == name)


def _parse_obj(path: pathlib.Path):
    """Vertices, uvs and the kept faces (with uv indices and group names) of an obj file."""
    vertices, uvs, faces, face_uvs, face_groups = [], [], [], [], []
    group = ""
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            vertices.append(line.split()[1:4])
        elif line.startswith("vt "):
            uvs.append(line.split()[1:3])
        elif line.startswith("g "):
            group = line.split()[1]
        elif line.startswith("f ") and group in KEPT_GROUPS:
            corners = [c.split("/") for c in line.split()[1:]]
            # Fan-split polygons (quads here) into triangles.
            for k in range(1, len(corners) - 1):
                tri = (corners[0], corners[k], corners[k + 1])
                faces.append([int(c[0]) - 1 for c in tri])
                face_uvs.append([int(c[1]) - 1 for c in tri])
                face_groups.append(group)
    return (
        np.asarray(vertices, np.float64),
        np.asarray(uvs, np.float64),
        np.asarray(faces, np.int64),
        np.asarray(face_uvs, np.int64),
        np.asarray(face_groups),
    )


def _read_target(path: pathlib.Path, num_vertices: int) -> np.ndarray:
    """A MakeHuman `.target.gz` (lines `index dx dy dz`) as dense [V, 3] float32 offsets."""
    offsets = np.zeros((num_vertices, 3), np.float32)
    with gzip.open(path, "rt") as f:
        rows = [line.split() for line in f if line.strip() and not line.startswith("#")]
    data = np.asarray(rows, np.float64).reshape(-1, 4)  # an empty target is all zeros
    offsets[data[:, 0].astype(np.int64)] = data[:, 1:4]
    return offsets


def _joint_vertices(spec: dict, groups: dict) -> np.ndarray:
    """Vertex indices whose mean places a bone end (rig strategies CUBE, VERTEX, MEAN)."""
    if spec["strategy"] == "CUBE":
        ranges = groups[spec["cube_name"]]
        return np.concatenate([np.arange(a, b + 1) for a, b in ranges])
    if spec["strategy"] == "VERTEX":
        return np.asarray([spec["vertex_index"]])
    return np.asarray(spec["vertex_indices"])


def _coarse_part(bone: str) -> str:
    """The coarse body part (COARSE_PARTS) a bone's skin belongs to."""
    side = bone[-2:] if bone.endswith((".L", ".R")) else ""
    for prefix, part in (
        ("upperarm", "upperarm"),
        ("lowerarm", "lowerarm"),
        ("upperleg", "upperleg"),
        ("lowerleg", "lowerleg"),
    ):
        if bone.startswith(prefix):
            return part + side
    if bone.startswith(("wrist", "metacarpal", "finger")):
        return "hand" + side
    if bone.startswith(("foot", "toe")):
        return "foot" + side
    if bone.startswith(("neck", "head", "jaw", "eye", "tongue")) or bone in HEAD_BONES:
        return "head"
    return "torso"


HEAD_BONES = {
    "levator02.L",
    "levator02.R",
    "levator03.L",
    "levator03.R",
    "levator04.L",
    "levator04.R",
    "levator05.L",
    "levator05.R",
    "levator06.L",
    "levator06.R",
    "oculi01.L",
    "oculi01.R",
    "oculi02.L",
    "oculi02.R",
    "orbicularis03.L",
    "orbicularis03.R",
    "orbicularis04.L",
    "orbicularis04.R",
    "oris01",
    "oris02",
    "oris03.L",
    "oris03.R",
    "oris04.L",
    "oris04.R",
    "oris05",
    "oris06",
    "oris06.L",
    "oris06.R",
    "oris07.L",
    "oris07.R",
    "risorius02.L",
    "risorius02.R",
    "risorius03.L",
    "risorius03.R",
    "special01",
    "special03",
    "special04",
    "special05.L",
    "special05.R",
    "special06.L",
    "special06.R",
    "temporalis01.L",
    "temporalis01.R",
    "temporalis02.L",
    "temporalis02.R",
}


@functools.lru_cache(maxsize=1)
def load_assets() -> BodyAssets:
    """Load (once per process) the vendored MakeHuman mesh, macro targets, rig and skin weights.

    Returns:
        BodyAssets.
    """
    vertices, uvs, faces, face_uvs, face_groups = _parse_obj(MAKEHUMAN / "base.obj")
    num_vertices = len(vertices)
    targets = {
        p.name.removesuffix(".target.gz"): _read_target(p, num_vertices)
        for p in sorted((MAKEHUMAN / "targets" / "macrodetails").glob("*.target.gz"))
    }
    groups = json.loads((MAKEHUMAN / "basemesh_vertex_groups.json").read_text())
    rig = json.loads((MAKEHUMAN / "rig.default.json").read_text())
    order: list[str] = []
    pending = dict(rig)
    while pending:  # parents before children
        for name in list(pending):
            parent = pending[name]["parent"]
            if not parent or parent in order:
                order.append(name)
                del pending[name]
    bones = tuple(
        Bone(
            name=name,
            parent=order.index(rig[name]["parent"]) if rig[name]["parent"] else -1,
            head_vertices=_joint_vertices(rig[name]["head"], groups),
            tail_vertices=_joint_vertices(rig[name]["tail"], groups),
        )
        for name in order
    )
    skin = json.loads((MAKEHUMAN / "weights.default.json").read_text())["weights"]
    weights = np.zeros((num_vertices, len(bones)), np.float32)
    for b, bone in enumerate(bones):
        pairs = np.asarray(skin.get(bone.name, []), np.float64).reshape(-1, 2)
        weights[pairs[:, 0].astype(np.int64), b] = pairs[:, 1]
    total = weights.sum(1, keepdims=True)
    # Unweighted vertices (joint cubes of unrigged helpers) follow the root.
    weights[total[:, 0] == 0, 0] = 1.0
    weights /= np.maximum(weights.sum(1, keepdims=True), 1e-12)
    bone_part = np.asarray([COARSE_PARTS.index(_coarse_part(b.name)) for b in bones])
    ends = [b.head_vertices for b in bones] + [b.tail_vertices for b in bones]
    joint_matrix = scipy.sparse.csr_matrix(
        (
            np.concatenate([np.full(len(e), 1.0 / len(e)) for e in ends]),
            (np.repeat(np.arange(len(ends)), [len(e) for e in ends]), np.concatenate(ends)),
        ),
        shape=(len(ends), num_vertices),
    )
    return BodyAssets(
        vertices=vertices,
        triangles=faces,
        triangle_uv=uvs[face_uvs],
        triangle_is_eye=np.isin(face_groups, EYE_GROUPS),
        targets=targets,
        bones=bones,
        weights=weights,
        vertex_part=bone_part[np.argmax(weights, axis=1)],
        skin_matrix=scipy.sparse.csr_matrix(weights.astype(np.float64)),
        joint_matrix=joint_matrix,
    )


@dataclass(frozen=True)
class Shape:
    """MakeHuman macro parameters, each in [0, 1] (MakeHuman's slider values).

    gender 0 female .. 1 male; age 0.5 = 25 years .. 1 = 90 years (only the young and old targets
    are vendored, so ages below 25 are not reachable); muscle and weight 0.5 = average; the three
    ethnic weights are normalised to sum to 1.
    """

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    african: float = 1 / 3
    asian: float = 1 / 3
    caucasian: float = 1 / 3


def _three_way(value: float) -> dict[str, float]:
    """MakeHuman's min/average/max interpolation of a [0, 1] slider (0.5 = average)."""
    if value < 0.5:
        return {"min": 1 - 2 * value, "average": 2 * value, "max": 0.0}
    return {"min": 0.0, "average": 2 - 2 * value, "max": 2 * value - 1}


def macro_target_weights(shape: Shape) -> dict[str, float]:
    """The weight of every vendored macro target, as MakeHuman's macro modifiers set them.

    Universal targets get gender x age x muscle x weight; ethnic targets get race x gender x age.

    Args:
        shape: the macro parameters.

    Returns:
        dict target name (file stem) -> weight.
    """
    gender = {"female": 1 - shape.gender, "male": shape.gender}
    age_old = float(np.clip(2 * shape.age - 1, 0, 1))
    age = {"young": 1 - age_old, "old": age_old}
    muscle = _three_way(shape.muscle)
    weight = _three_way(shape.weight)
    race = np.asarray([shape.african, shape.asian, shape.caucasian], np.float64)
    race = race / max(race.sum(), 1e-12)
    out: dict[str, float] = {}
    for g, wg in gender.items():
        for a, wa in age.items():
            for m, wm in muscle.items():
                for w, ww in weight.items():
                    out[f"universal-{g}-{a}-{m}muscle-{w}weight"] = wg * wa * wm * ww
            for r, wr in zip(("african", "asian", "caucasian"), race, strict=True):
                out[f"{r}-{g}-{a}"] = float(wr) * wg * wa
    return out


def shaped_vertices(assets: BodyAssets, shape: Shape) -> np.ndarray:
    """The base mesh with the macro targets of `shape` applied.

    Args:
        assets: the loaded assets.
        shape: the macro parameters.

    Returns:
        [V, 3] float64 positions.
    """
    vertices = assets.vertices.copy()
    for name, w in macro_target_weights(shape).items():
        if w > 0:
            vertices += w * assets.targets[name]
    return vertices


def joint_positions(assets: BodyAssets, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bone heads and tails placed on a (shaped) mesh, the way MakeHuman fits its rig.

    Args:
        assets: the loaded assets.
        vertices: [V, 3] shaped positions.

    Returns:
        heads [B, 3], tails [B, 3].
    """
    ends = assets.joint_matrix @ vertices
    return ends[: len(assets.bones)], ends[len(assets.bones) :]


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix [3, 3] of `angle` radians about `axis` (Rodrigues)."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    cross = np.asarray([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def bone_transforms(
    assets: BodyAssets, heads: np.ndarray, rotations: dict[str, np.ndarray]
) -> np.ndarray:
    """Forward kinematics: the world transform of every bone for rotations about the bone heads.

    Each rotation is expressed in rest-pose world axes and turns the bone (and, through the chain,
    its children) about its head: G_b(x) = G_parent(R_b (x - h_b) + h_b).

    Args:
        assets: the loaded assets.
        heads: [B, 3] rest bone heads.
        rotations: bone name -> [3, 3] rotation (others stay at rest).

    Returns:
        [B, 3, 4] affine transforms (rotation | translation).
    """
    transforms = np.zeros((len(assets.bones), 3, 4))
    for b, bone in enumerate(assets.bones):
        if bone.name not in rotations and bone.parent >= 0:
            transforms[b] = transforms[bone.parent]  # an unrotated bone follows its parent
            continue
        rotation = rotations.get(bone.name, np.eye(3))
        local = np.concatenate([rotation, (heads[b] - rotation @ heads[b])[:, None]], axis=1)
        if bone.parent < 0:
            transforms[b] = local
        else:
            parent = transforms[bone.parent]
            transforms[b, :, :3] = parent[:, :3] @ local[:, :3]
            transforms[b, :, 3] = parent[:, :3] @ local[:, 3] + parent[:, 3]
    return transforms


def skin(assets: BodyAssets, vertices: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Linear blend skinning: v' = sum_b w_vb G_b(v).

    Args:
        assets: the loaded assets (skin weights [V, B]).
        vertices: [V, 3] rest positions.
        transforms: [B, 3, 4] bone transforms.

    Returns:
        [V, 3] posed positions.
    """
    blended = (assets.skin_matrix @ transforms.reshape(len(transforms), 12)).reshape(-1, 3, 4)
    return np.einsum("vij,vj->vi", blended[:, :, :3], vertices) + blended[:, :, 3]


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (unused vertices get +z).

    Args:
        vertices: [V, 3] positions.
        triangles: [F, 3] vertex indices.

    Returns:
        [V, 3] unit normals.
    """
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)  # length = 2 x area: area weighting for free
    normals = np.zeros_like(vertices)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(
                triangles[:, k], weights=face_normals[:, axis], minlength=len(vertices)
            )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    fallback = np.asarray([0.0, 0.0, 1.0])
    return np.where(length > 1e-12, normals / np.maximum(length, 1e-12), fallback)
