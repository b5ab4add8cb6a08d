"""The simulated P-Nor of one view: an imperfect body fit (paper §3 "Guidance Maps";
docs/model.md#guidance-components, docs/data.md#guidance).

P-Nor is the normal map of an SMPL-like body fit: the same camera on a body with a slightly wrong
shape and pose, without clothing detail. The map itself, and DensePose (of the GT body), are drawn
by `hafmat_jax.body_guidance`, which a photo's body fit (`hafmat_jax.body_fit`) uses too; the HM and
AFHR priors, which are predicted from the photo, live in `priors`.
"""

from __future__ import annotations

import numpy as np

from hafmat_jax import body, body_guidance
from train.synth import subjects


def jittered_pnor_map(
    subject: subjects.Subject, camera: subjects.Camera, size: int, rng: np.random.Generator
) -> np.ndarray:
    """P-Nor: the normals of a body fit that is slightly off, seen by the view's camera.

    An SMPL-like fit finds the shape and pose only roughly and no clothing detail, so the fit's
    body has every macro slider and joint angle jittered (`subjects.jitter_shape`, 4° per angle)
    and its normals are the smooth vertex normals.

    Args:
        subject: the subject (its true shape and pose).
        camera: the view's camera.
        size: resolution.
        rng: the view's fit stream (draws the pose offsets, then the shape's).

    Returns:
        [size, size, 3] stored normals, 0 outside the fit's silhouette (not the GT mask).
    """
    assets = body.load_assets()
    fit_pose = {k: v + rng.normal(0, 4.0) for k, v in subject.pose.items()}
    _, _, fit_posed = subjects.posed_body(subjects.jitter_shape(subject.shape, rng), fit_pose)
    fit_normals = camera.directions(body.vertex_normals(fit_posed, assets.triangles))
    return body_guidance.pnor_map(camera.points(fit_posed), fit_normals, size, size)
