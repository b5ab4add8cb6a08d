"""Training, data, evaluation and the `hafmat` command line (depends on hafmat_jax and bsdf).

The training API: ``train.run(train.TrainConfig(data=..., out=..., steps=...)) -> RunResult``.
"""

from train.config import TrainConfig
from train.loop import RunResult, run

__all__ = ["RunResult", "TrainConfig", "run"]
