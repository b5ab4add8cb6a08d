"""Where mediapipe puts each BlazePose keypoint on the MakeHuman body: the fit's anchors.

    python -m tools.calibrate_keypoints DATA [--split train] [--radius 1.5] [--json FILE]

On every view of a split of a `hafmat synth` dataset the true posed body and camera are rebuilt
from meta.json's seed (`train.synth.view.view_camera`), and `find_person` runs on the photo. For
each keypoint `body_fit.KEYPOINT_ANCHORS` names, every candidate within `--radius` decimetres
(rest pose) of the current anchor, skin vertices and rig bone ends (posed by their own bone, as
the fit poses them), is projected into each view; the candidate whose projections lie nearest
mediapipe's visible keypoints (mean distance, each view's capped at 10 px so a bad detection
cannot decide) is printed beside the current anchor, as a `KEYPOINT_ANCHORS` entry. Calibrate on
other subjects than the fit is validated on: the train split, when the test split validates
(docs/predict.md).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from hafmat_jax import body, body_fit, io
from hafmat_jax.person import KEYPOINT_NAMES, VISIBLE, find_person
from train.synth import subjects, view

ROOT = pathlib.Path(__file__).resolve().parents[1]

CAP_PX = 10.0


def mirror(assets, anchor):
    """The anchor on the body's other side: the mirrored vertex (x -> -x) or the .L/.R bone."""
    kind, where = anchor
    if kind != "vertex":
        swap = {".L": ".R", ".R": ".L"}
        return kind, where[:-2] + swap[where[-2:]] if where[-2:] in swap else where
    used = np.unique(assets.triangles)
    target = assets.vertices[where] * np.asarray([-1.0, 1.0, 1.0])
    return kind, int(used[np.argmin(np.linalg.norm(assets.vertices[used] - target, axis=1))])


def candidates(assets, radius):
    """Per anchored keypoint: [anchor] within `radius` (rest pose) of the current anchor; a
    right-side keypoint's are the mirrors of its left twin's, in the same order, so that each
    pair is calibrated as one (the body and the detector are left-right symmetric)."""
    heads, tails = body.joint_positions(assets, assets.vertices)
    used = np.unique(assets.triangles)
    options = [("vertex", int(v)) for v in used]
    positions = [assets.vertices[v] for v in used]
    for b, bone in enumerate(assets.bones):
        options += [("head", bone.name), ("tail", bone.name)]
        positions += [heads[b], tails[b]]
    positions = np.stack(positions)
    table = {}
    for name, anchor in body_fit.KEYPOINT_ANCHORS.items():
        if name.startswith("right_"):
            continue
        current = positions[options.index(anchor)]
        near = np.flatnonzero(np.linalg.norm(positions - current, axis=1) <= radius)
        table[name] = [options[i] for i in near]
        if name.startswith("left_"):
            table["right_" + name[5:]] = [mirror(assets, options[i]) for i in near]
    return table


def project_candidates(assets, table, subject, seed, subject_index, view_index, size):
    """Per keypoint: [C, 2] photo-pixel projections of its candidates on the view's true body."""
    shaped, heads, posed = subjects.posed_body(subject.shape, subject.pose)
    _, _, camera = view.view_camera(posed, seed, subject_index, view_index)
    transforms = body.bone_transforms(assets, heads, subjects.pose_rotations(heads, subject.pose))
    rest_heads, rest_tails = body.joint_positions(assets, shaped)
    out = {}
    for name, options in table.items():
        points = []
        for kind, where in options:
            if kind == "vertex":
                points.append(posed[where])
            else:
                b = assets.bone_index(where)
                end = (rest_heads if kind == "head" else rest_tails)[b]
                points.append(transforms[b, :, :3] @ end + transforms[b, :, 3])
        ndc = camera.points(np.stack(points))
        # [-1, 1]^2 to keypoint pixels (the frame's edges are 0 and size, as mediapipe's).
        out[name] = np.stack([(ndc[:, 0] + 1) / 2 * size, (1 - ndc[:, 1]) / 2 * size], axis=1)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", type=pathlib.Path)
    parser.add_argument("--split", default="train")
    parser.add_argument("--radius", type=float, default=1.5, help="decimetres around the anchor")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    meta = json.loads((args.data / "meta.json").read_text())
    seed = int(meta["generator"]["seed"])
    assets = body.load_assets()
    table = candidates(assets, args.radius)
    errors: dict[str, list[np.ndarray]] = {name: [] for name in table}
    for folder in sorted((args.data / args.split).glob("subject_*/view_*")):
        subject_index, view_index = int(folder.parent.name[-4:]), int(folder.name[-2:])
        photo = io.read_image(folder / "image.png", channels=3)
        person = find_person(photo)
        projected = project_candidates(
            assets,
            table,
            subjects.sample_subject(seed, subject_index),
            seed,
            subject_index,
            view_index,
            photo.shape[0],
        )
        for name, points in projected.items():
            k = KEYPOINT_NAMES.index(name)
            if person.visibility[k] > VISIBLE:
                distance = np.linalg.norm(points - person.keypoints[k], axis=1)
                errors[name].append(np.minimum(distance, CAP_PX))
    report = {}
    for name, options in table.items():
        if name.startswith("right_"):
            continue
        twin = "right_" + name[5:] if name.startswith("left_") else None
        pooled = errors[name] + (errors[twin] if twin else [])
        if not pooled:
            continue
        mean = np.mean(pooled, axis=0)
        best = int(np.argmin(mean))
        for key in (name, twin) if twin else (name,):
            current = options.index(body_fit.KEYPOINT_ANCHORS[name])
            chosen = table[key][best]
            report[key] = {
                "current": list(body_fit.KEYPOINT_ANCHORS[key]),
                "current_px": float(mean[current]),
                "best": list(chosen),
                "best_px": float(mean[best]),
                "views": len(pooled),
            }
            print(
                f'    "{key}": {tuple(chosen)!r},  # {mean[best]:.2f} px (pair mean; was '
                f"{body_fit.KEYPOINT_ANCHORS[key]}: {mean[current]:.2f} px)"
            )
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
