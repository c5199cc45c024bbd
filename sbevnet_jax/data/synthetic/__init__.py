"""Synthetic stereo street scenes in the authors' dataset layout.

`python -m sbevnet_jax.data.synthetic --out DIR` renders a dataset; `generate(out_dir, ...)`
does the same from Python and `ensure_dataset(config)` renders the configured one on demand.
Modules: scene (town styles, roads, object placement), raycast (numpy ray casting), textures
(view-consistent procedural textures), render (images, disparity, BEV label, visibility, IPM),
writer (files, dataset.json, worker processes).
"""
from sbevnet_jax.data.synthetic.writer import (  # noqa: F401
    CARLA_GEOMETRY, check_geometry_matches, ensure_dataset, generate, make_sample,
    resolve_geometry)
