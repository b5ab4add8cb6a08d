"""A training run, from its flags to its checkpoints (`train.run` is `loop.run`).

- `config`: `TrainConfig`, every `hafmat train` flag as a typed, checked field.
- `session`: `init_or_resume`, the `Session` a run steps (data, model, mesh, jitted step, state).
- `loop`: `run`, `train_steps`, `RunResult` and the exit codes; metrics.jsonl.
- `stop`: SIGINT / SIGTERM during a run, and how to continue it.
- `held_out`: the held-out PSNR of `--eval-every`.
- `step`: `TrainState`, the jitted data-parallel train step, batch sharding, the predict function.
- `losses`: eq. 9-11; `vgg`: the perceptual network of the VGG term.
- `checkpoint`: save, find, read, verify, load and prune checkpoints; what meta.json records.
- `devices`: JAX start-up (host devices, multi-host) and the mesh's devices.
- `blend`: the per-map prior blend fitted on the training split (the residual head's base).
"""
