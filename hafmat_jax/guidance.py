"""The 12 guidance components (paper §3, "Guidance Maps"): names, channels, encodings, assembly.

The hybrid guidance G = {I, G_pnor, G_dp, P_HM, P_AFHR} is fed to the guidance encoder as one
channel-concatenated tensor. Every component is encoded in [0, 1]: normal-type maps store (n+1)/2,
diffuse-type maps are sRGB-encoded, the scalar maps are linear and DensePose stores (I/24, U, V).
"""

import jax.numpy as jnp

from hafmat_jax import schema
from hafmat_jax.errors import InputError

# The component list lives in the schema; these aliases keep `guidance.COMPONENTS` readable here.
COMPONENTS = schema.GUIDANCE_COMPONENTS
ENCODINGS = schema.GUIDANCE_ENCODINGS
HM_COMPONENTS = schema.HM_COMPONENTS
AFHR_COMPONENTS = schema.AFHR_COMPONENTS


def check_names(names, argument: str = "components") -> tuple[str, ...]:
    """Validates component names and returns them in `COMPONENTS` order.

    Args:
        names: an iterable of component names.
        argument: what to call `names` in the error message.

    Returns:
        The names, de-duplicated, in `COMPONENTS` order.

    Raises:
        InputError: an unknown name (the message lists the valid ones).
    """
    names = tuple(names)
    for name in names:
        if name not in COMPONENTS:
            valid = ", ".join(COMPONENTS)
            raise InputError(f"{argument}: unknown guidance component {name!r} (valid: {valid})")
    return tuple(name for name in COMPONENTS if name in names)


def components_for(cfg) -> tuple[str, ...]:
    """The guidance components a model config uses, in `COMPONENTS` order.

    Args:
        cfg: a `hafmat_jax.config.ModelConfig`.

    Returns:
        The component names; empty when the config has no guidance encoder (w/o Guid).
    """
    if not cfg.use_guidance:
        return ()
    return check_names(cfg.components, "cfg.components")


def channels(components) -> int:
    """The total channel count of the given components (the guidance encoder's input width)."""
    return sum(COMPONENTS[name] for name in check_names(components))


def path_in_view(name: str) -> str:
    """Where a component is stored inside a dataset view folder (docs/data.md#dataset-layout),
    relative, as PNG.

    The photo is ``image.png``; every other component is ``guidance/NAME.png`` (readers also accept
    the same name with ``.exr``).
    """
    check_names([name], "name")
    return "image.png" if name == "image" else f"guidance/{name}.png"


def assemble(inputs: dict, components) -> jnp.ndarray:
    """Concatenates the selected guidance components along channels, in `COMPONENTS` order.

    Args:
        inputs: a dict with one [B, H, W, C_name] array per component name ("image" is the photo).
        components: the names to use (e.g. `components_for(cfg)`).

    Returns:
        [B, H, W, sum of C_name].

    Raises:
        InputError: a component is missing, has the wrong channel count, or a batch/size different
            from the first component; the message names it.
    """
    names = check_names(components)
    if not names:
        raise InputError("components: no guidance components selected")
    reference_shape = None
    reference_name = None
    maps = []
    for name in names:
        if name not in inputs:
            raise InputError(f"inputs: missing guidance component {name!r}")
        value = jnp.asarray(inputs[name])
        if value.ndim != 4 or value.shape[-1] != COMPONENTS[name]:
            raise InputError(
                f"inputs[{name!r}]: expected shape [B, H, W, {COMPONENTS[name]}], "
                f"got {list(value.shape)}"
            )
        if reference_shape is None:
            reference_shape, reference_name = value.shape[:3], name
        elif value.shape[:3] != reference_shape:
            raise InputError(
                f"inputs[{name!r}]: batch/size {list(value.shape[:3])} differs from "
                f"{reference_name!r} {list(reference_shape)}"
            )
        maps.append(value)
    return jnp.concatenate(maps, axis=-1)
