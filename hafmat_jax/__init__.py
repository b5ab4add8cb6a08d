"""hafmat_jax: the HAFMat network in pure JAX (params are pytrees, layers are pure functions).

Submodules are imported on demand, e.g. ``from hafmat_jax import io, model, config``.
"""

__version__ = "0.1.0"
