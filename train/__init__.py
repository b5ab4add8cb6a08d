"""Training, data, evaluation and the `hafmat` command line (depends on hafmat_jax and bsdf).

The rooms: `train.training` (a run: config, loop, step, losses, checkpoints, devices),
`train.data` (reading and checking datasets), `train.synth` (writing synthetic ones),
`train.experiments` (Table 1, Table 2, Fig. 5, results and plots), `train.console` (how every
command talks to the user), `train.demo` and, on top, `train.cli`.

The training API: ``train.run(train.TrainConfig(data=..., out=..., steps=...)) -> RunResult``.
"""

from train.training.config import TrainConfig
from train.training.loop import RunResult, run

__all__ = ["RunResult", "TrainConfig", "run"]
