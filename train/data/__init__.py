"""Datasets in the layout of docs/data.md#dataset-layout: reading them, and checking them whole.

- `reader`: `read_meta` and `Dataset` (validation, loading, shuffled and sharded batches),
  `iterate` (the resumable data order of a run); its public names are re-exported here.
- `prefetch`: `Prefetcher`, batches decoded ahead in background threads.
- `check`: `hafmat check-data`, every file of a dataset decoded and every problem listed.

Writing synthetic datasets is `train.synth`.
"""

from train.data.reader import (
    CALIBRATED_GENERATOR,
    BadSampleError,
    Dataset,
    Sample,
    generator_note,
    iterate,
    read_meta,
)

__all__ = [
    "CALIBRATED_GENERATOR",
    "BadSampleError",
    "Dataset",
    "Sample",
    "generator_note",
    "iterate",
    "read_meta",
]
