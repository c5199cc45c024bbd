"""Data: the authors' dataset layout, the synthetic generator and the grain pipeline.

  authors_format  reader of `dataset.json` (decodes as the authors' loader did)
  check           `python -m sbevnet_jax.data.check DATASET_JSON`
  synthetic       `python -m sbevnet_jax.data.synthetic --out DIR` (ray-cast street scenes)
  pipeline        grain train / eval batches (imports grain: import it explicitly)

Conventions (axes, row 0, label ids, files): docs/data.md.
"""
from sbevnet_jax.data.authors_format import (  # noqa: F401
    AuthorsDataset, DatasetError, ReaderSpec, SAMPLE_KEYS)
