"""bsdf: the paper's Disney BSDF as a functional, differentiable JAX shader library (DESIGN §4, §9).

Everything is a pure function of arrays (jit-able, vmap-able, differentiable, float64-safe).
Depends on jax and numpy only.
"""

from bsdf.disney import disney_bsdf, hafmat_bsdf
from bsdf.envmap import (
    envmap_directions,
    envmap_lights,
    envmap_solid_angles,
    sh9_irradiance,
    sh9_project,
)
from bsdf.lights import DirectionalLights, PointLights, eval_point_light, hemisphere_rig
from bsdf.render import (
    Materials,
    linear_to_srgb,
    materials_from_encoded,
    pixel_positions,
    render,
    shade,
    srgb_to_linear,
)

__all__ = [
    "DirectionalLights",
    "Materials",
    "PointLights",
    "disney_bsdf",
    "envmap_directions",
    "envmap_lights",
    "envmap_solid_angles",
    "eval_point_light",
    "hafmat_bsdf",
    "hemisphere_rig",
    "linear_to_srgb",
    "materials_from_encoded",
    "pixel_positions",
    "render",
    "sh9_irradiance",
    "sh9_project",
    "shade",
    "srgb_to_linear",
]
