"""Prediction: a trained checkpoint and stereo pairs in, BEV layouts and pictures out.

Every step from a checkpoint to a predicted layout lives in this package:

* `inference`: `make_predict_fn(config)`, the pure jitted function for other JAX code
  (`sbevnet_jax.make_predict_fn`), and the cache of jitted functions every frame shares.
* `cameras`: how a camera is stated (`--camera`, KITTI calibration files, the checkpoint's),
  resizing images to the network size (`Resize`), the field of view and the refusals.
* `predictor`: the numpy API, `Predictor(config, variables)(left_u8, right_u8, camera=...)`.
* `runner`: `predict.py`'s runner, image files and folders in, pictures and a GIF out.
* `export`: the inference function with its weights as one jax.export file
  (`python -m sbevnet_jax.predict.export`).

The tables the network samples through (stereo, IPM, the RGB IPM picture) come from
`sbevnet_jax.geometry`; the pictures from `sbevnet_jax.viz`. See docs/predict.md.
"""
