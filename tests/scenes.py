"""Material maps the shader tests share."""

import jax.numpy as jnp
import numpy as np

import bsdf


def edge_materials(rng: np.random.Generator, height: int, width: int, dtype) -> bsdf.Materials:
    """Maps on every edge, drawn from `rng`: zero, camera-facing, grazing and back-facing normals
    (rows 0-3), roughness, specular and sss at 0, 1 or in between, a random albedo. [H, W, C]."""
    normal = rng.normal(size=(height, width, 3))
    normal[0] = 0.0  # zero vectors (a masked pixel's stored normal)
    normal[1] = [0.0, 0.0, 1.0]  # facing the camera exactly: n.wo = 1, clip's tie
    normal[2] = [1.0, 0.0, 0.0]  # grazing view
    normal[3, :, 2] = -np.abs(normal[3, :, 2])  # facing away
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-30)

    def channel():
        pick = rng.integers(0, 3, size=(height, width, 1))
        return np.where(pick == 0, 0.0, np.where(pick == 1, 1.0, rng.uniform(size=pick.shape)))

    maps = (normal, rng.uniform(size=(height, width, 3)), channel(), channel(), channel())
    return bsdf.Materials(*(jnp.asarray(x, dtype) for x in maps))
