"""hafmat_jax.metrics.masked_psnr (docs/training.md#metrics) against scikit-image and a hand
computation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from skimage.metrics import peak_signal_noise_ratio

from hafmat_jax.errors import InputError
from hafmat_jax.metrics import PSNR_CAP, masked_psnr


def _case(channels=3, seed=0):
    rng = np.random.default_rng(seed)
    reference = rng.uniform(size=(16, 12, channels))
    estimate = np.clip(reference + rng.normal(scale=0.05, size=reference.shape), 0.0, 1.0)
    mask = np.zeros((16, 12, 1))
    mask[4:12, 2:9] = 1.0
    return reference, estimate, mask


@pytest.mark.parametrize("channels", [1, 3])
def test_numpy_matches_scikit_image_on_the_masked_pixels(channels):
    reference, estimate, mask = _case(channels)
    inside = mask[..., 0] > 0.5
    expected = peak_signal_noise_ratio(reference[inside], estimate[inside], data_range=1.0)
    got = masked_psnr(reference, estimate, mask)
    assert isinstance(got, float)
    assert got == pytest.approx(expected, rel=1e-12)
    # a [H, W] mask reads the same as [H, W, 1]
    assert masked_psnr(reference, estimate, mask[..., 0]) == got


def test_jax_float32_agrees_with_numpy_and_runs_under_jit():
    reference, estimate, mask = _case()
    expected = masked_psnr(reference, estimate, mask)
    args = [jnp.asarray(a, jnp.float32) for a in (reference, estimate, mask)]
    eager = masked_psnr(*args)
    jitted = jax.jit(masked_psnr)(*args)
    assert eager.shape == () and eager.dtype == jnp.float32
    assert float(eager) == pytest.approx(expected, rel=1e-5)
    assert float(jitted) == pytest.approx(expected, rel=1e-5)


def test_both_images_are_clamped_and_outside_pixels_ignored():
    reference = np.full((8, 8, 1), 0.5)
    estimate = reference.copy()
    estimate[0, 0] = -3.0  # outside the mask
    estimate[4, 4] = 0.6  # inside: the only error
    estimate[5, 5] = 1.0
    reference[5, 5] = 7.0  # clamped to 1: no error
    mask = np.zeros((8, 8, 1))
    mask[2:, 2:] = 1.0
    expected = 10.0 * math.log10(1.0 / (0.01 / 36))
    assert masked_psnr(reference, estimate, mask) == pytest.approx(expected, rel=1e-12)
    as_jax = [jnp.asarray(a, jnp.float32) for a in (reference, estimate, mask)]
    assert float(masked_psnr(*as_jax)) == pytest.approx(expected, rel=1e-5)


def test_the_cap_and_the_empty_mask():
    reference, estimate, mask = _case()
    assert masked_psnr(reference, reference, mask) == PSNR_CAP
    assert float(masked_psnr(jnp.asarray(reference), jnp.asarray(reference), mask)) == PSNR_CAP
    # an error below the MSE floor 1e-10 also scores the cap, never more
    assert masked_psnr(reference, reference + 1e-7 * (reference < 0.5), mask) == PSNR_CAP
    empty = np.zeros_like(mask)
    with pytest.raises(InputError, match="empty mask"):
        masked_psnr(reference, estimate, empty)
    with pytest.raises(InputError, match="empty mask"):
        masked_psnr(jnp.asarray(reference), jnp.asarray(estimate), jnp.asarray(empty))
    # traced, the mask cannot be checked: an empty one scores the cap
    traced = jax.jit(masked_psnr)(jnp.asarray(reference), jnp.asarray(estimate), empty)
    assert float(traced) == PSNR_CAP


def test_gradients_are_correct(x64):
    reference, estimate, mask = _case(seed=2)
    # keep the estimate off the clamp edges, where the PSNR has a kink
    estimate = jnp.asarray(0.1 + 0.8 * estimate)
    check_grads(
        lambda e: masked_psnr(jnp.asarray(reference), e, jnp.asarray(mask)),
        (estimate,),
        order=1,
        modes=("rev",),
        eps=1e-6,
        atol=1e-6,
        rtol=1e-6,
    )
