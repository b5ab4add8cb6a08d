"""The held-out evaluation of a run (`--eval-every`): masked PSNR of the five maps on the first
`--eval-samples` test samples, gathered over every process of a multi-host run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from train.training.session import Session


def evaluate_held_out(session: Session) -> dict[str, float]:
    """Masked PSNR (docs/training.md#metrics) of the five maps on the first `eval_samples` held-out
    samples."""
    import numpy as np

    from hafmat_jax.metrics import masked_psnr
    from hafmat_jax.schema import MAP_NAMES, MASK
    from train.training import step

    predict = step.make_predict(session.model_config, session.mesh)
    scores: dict[str, list[float]] = {name: [] for name in MAP_NAMES}
    wanted = min(session.config.eval_samples, len(session.test_set))
    batches = session.test_set.batches(
        session.local_batch, seed=0, drop_last=False, prefetch=0, shard=session.shard
    )
    seen = 0
    try:
        for batch in batches:
            if seen >= wanted:
                break
            sharded = step.shard_batch(batch, session.mesh, session.model_config)
            inputs = {k: v for k, v in sharded.items() if k not in MAP_NAMES}
            maps = predict(session.state.params, session.state.frozen, inputs)
            maps = {k: _gather(v) for k, v in maps.items()}
            truth = {k: _gather(sharded[k]) for k in (*MAP_NAMES, MASK)}
            valid = _gather_valid(batch["valid"])
            for b in range(truth[MASK].shape[0]):
                if seen >= wanted or not valid[b] or not truth[MASK][b].any():
                    continue
                for name in MAP_NAMES:
                    psnr = masked_psnr(truth[name][b], maps[name][b], truth[MASK][b])
                    scores[name].append(psnr)
                seen += 1
    finally:
        batches.close()
    result = {f"psnr_{k}": float(np.mean(v)) for k, v in scores.items() if v}
    if result:
        result["psnr_material"] = float(np.mean(list(result.values())))
    return result


def _gather(array) -> Any:
    """A batch-sharded global array as one host array (all processes' rows)."""
    import numpy as np
    from jax.experimental import multihost_utils

    if array.is_fully_addressable:
        return np.asarray(array)
    return np.asarray(multihost_utils.process_allgather(array, tiled=True))


def _gather_valid(valid) -> Any:
    """The batch's `valid` flags of every process, in global batch order."""
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    if jax.process_count() == 1:
        return np.asarray(valid)
    return np.asarray(multihost_utils.process_allgather(np.asarray(valid), tiled=True))
