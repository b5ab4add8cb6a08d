"""VGG16 features for the perceptual term of L_relit (eq. 11), as pure functions.

The perceptual ("VGG") loss of the paper compares VGG16 activations of the relit images. We keep the
convolutional trunk up to relu4_3 (the four layers relu1_2, relu2_2, relu3_3, relu4_3 are compared),
channels-last with HWIO kernels. Weights come from a torchvision ``vgg16`` state dict saved as
``.safetensors`` and converted once by :func:`convert_file` (``hafmat convert-vgg IN OUT``);
nothing is downloaded at run time.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from hafmat_jax import weights
from hafmat_jax.errors import InputError

# (name, torchvision index in `features`, input channels, output channels), up to conv4_3.
CONV_LAYERS: tuple[tuple[str, int, int, int], ...] = (
    ("conv1_1", 0, 3, 64),
    ("conv1_2", 2, 64, 64),
    ("conv2_1", 5, 64, 128),
    ("conv2_2", 7, 128, 128),
    ("conv3_1", 10, 128, 256),
    ("conv3_2", 12, 256, 256),
    ("conv3_3", 14, 256, 256),
    ("conv4_1", 17, 256, 512),
    ("conv4_2", 19, 512, 512),
    ("conv4_3", 21, 512, 512),
)
# The activations the perceptual loss compares; a 2x2 max-pool follows each of the first three.
FEATURE_LAYERS: tuple[str, ...] = ("relu1_2", "relu2_2", "relu3_3", "relu4_3")
_POOL_AFTER = ("conv1_2", "conv2_2", "conv3_3")
FORMAT = "hafmat-vgg16/1"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def init_params(key: jax.Array) -> dict:
    """Random (He-normal) VGG16 trunk weights, for tests and shape checks.

    Args:
        key: a JAX PRNG key.

    Returns:
        {"conv1_1": {"kernel": [3, 3, 3, 64], "bias": [64]}, ..., "conv4_3": {...}}.
    """
    params = {}
    for (name, _, c_in, c_out), k in zip(CONV_LAYERS, jax.random.split(key, len(CONV_LAYERS))):
        scale = np.sqrt(2.0 / (9 * c_in))
        params[name] = {
            "kernel": scale * jax.random.normal(k, (3, 3, c_in, c_out), jnp.float32),
            "bias": jnp.zeros((c_out,), jnp.float32),
        }
    return params


def imagenet_normalize(images: jax.Array) -> jax.Array:
    """Map sRGB images in [0, 1] to the ImageNet-normalised input torchvision's VGG16 expects.

    Args:
        images: [..., H, W, 3] sRGB in [0, 1].

    Returns:
        [..., H, W, 3] (images - mean) / std.
    """
    mean = jnp.asarray(IMAGENET_MEAN, images.dtype)
    std = jnp.asarray(IMAGENET_STD, images.dtype)
    return (images - mean) / std


def _conv3x3_relu(layer: dict, x: jax.Array) -> jax.Array:
    kernel = layer["kernel"].astype(x.dtype)
    y = jax.lax.conv_general_dilated(
        x, kernel, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return jax.nn.relu(y + layer["bias"].astype(x.dtype))


def _max_pool2x2(x: jax.Array) -> jax.Array:
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")


def features(params: dict, images: jax.Array) -> dict[str, jax.Array]:
    """VGG16 activations relu1_2, relu2_2, relu3_3, relu4_3 of sRGB images.

    Args:
        params: weights from :func:`init_params`, :func:`load_file` or :func:`convert_state_dict`.
        images: [B, H, W, 3] sRGB in [0, 1] (ImageNet normalisation is applied here).

    Returns:
        {"relu1_2": [B, H, W, 64], "relu2_2": [B, H/2, W/2, 128], "relu3_3": [B, H/4, W/4, 256],
        "relu4_3": [B, H/8, W/8, 512]}.
    """
    x = imagenet_normalize(images)
    out = {}
    for name, _, _, _ in CONV_LAYERS:
        x = _conv3x3_relu(params[name], x)
        if name in ("conv1_2", "conv2_2", "conv3_3", "conv4_3"):
            out["relu" + name[4:]] = x
        if name in _POOL_AFTER:
            x = _max_pool2x2(x)
    return out


def convert_state_dict(state: dict[str, np.ndarray], source: str = "state dict") -> dict:
    """Convert a torchvision ``vgg16`` state dict (OIHW kernels) to our params (HWIO kernels).

    Keys ``features.N.weight`` / ``features.N.bias`` of the ten convolutions up to conv4_3 are
    used; everything else (later convolutions, the classifier) is ignored. A ``module.`` prefix
    (DataParallel) is accepted.

    Args:
        state: name -> array, as in ``torchvision.models.vgg16().state_dict()``.
        source: what to call the input in error messages (a file name).

    Returns:
        params as in :func:`init_params`, float32.

    Raises:
        InputError: a needed key is missing or has the wrong shape.
    """
    state = {k.removeprefix("module."): v for k, v in state.items()}
    params = {}
    for name, index, c_in, c_out in CONV_LAYERS:
        weight_key, bias_key = f"features.{index}.weight", f"features.{index}.bias"
        for key in (weight_key, bias_key):
            if key not in state:
                raise InputError(
                    f"{source}: missing '{key}' (is this a torchvision vgg16 state dict?)"
                )
        weight = np.asarray(state[weight_key], np.float32)
        bias = np.asarray(state[bias_key], np.float32)
        if weight.shape != (c_out, c_in, 3, 3) or bias.shape != (c_out,):
            raise InputError(
                f"{source}: '{weight_key}' has shape {weight.shape} (bias {bias.shape}), "
                f"expected {(c_out, c_in, 3, 3)} (bias {(c_out,)}) for vgg16 {name}"
            )
        params[name] = {"kernel": np.ascontiguousarray(weight.transpose(2, 3, 1, 0)), "bias": bias}
    return params


def _read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable .safetensors file ({e})") from None


def convert_file(in_path: str | os.PathLike, out_path: str | os.PathLike) -> None:
    """``hafmat convert-vgg IN OUT``: torchvision vgg16 weights -> ours (both .safetensors).

    Args:
        in_path: a torchvision ``vgg16`` state dict saved with ``safetensors.torch.save_file``.
        out_path: where to write our params (written atomically); keys ``conv1_1/kernel``, ...

    Raises:
        InputError: the input is missing, unreadable, or not a vgg16 state dict.
    """
    params = convert_state_dict(_read_safetensors(in_path), source=str(in_path))
    weights.save_params(out_path, params, config={"format": FORMAT})


def load_file(path: str | os.PathLike) -> dict:
    """Read weights written by :func:`convert_file`.

    Args:
        path: a converted ``.safetensors`` file.

    Returns:
        params as in :func:`init_params` (jax arrays, float32).

    Raises:
        InputError: the file is missing, unreadable, or a layer is missing or mis-shaped.
    """
    like = {
        name: {
            "kernel": jax.ShapeDtypeStruct((3, 3, c_in, c_out), jnp.float32),
            "bias": jax.ShapeDtypeStruct((c_out,), jnp.float32),
        }
        for name, _, c_in, c_out in CONV_LAYERS
    }
    return jax.tree_util.tree_map(jnp.asarray, weights.load_params(path, like=like))
