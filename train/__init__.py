"""Training, data, evaluation and the `hafmat` command line (depends on hafmat_jax and bsdf)."""
