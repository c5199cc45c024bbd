"""The studies' rows and the paper's numbers.

A study is a list of rows (`Row`: a name and config overrides on top of the base config,
`configs/synthetic.py` by default); every row is trained and evaluated once per seed
(`runner`). The studies (`STUDIES`):

  ablation         the paper's variants (stereo, stereo+rgb_ipm, stereo+feat_ipm, full, cmd,
                   ipm_unet) and the Pseudo-LiDAR baselines; seed ensembles; distance curves
  data_amount      `full` at train_fraction 0.1, 0.25, 0.5, 1.0
  geometry         faithful vs `model.exact_geometry` (full and stereo), with distance curves
  probe            the disparity probe (`probe.run_probe`) of stereo, cmd and full runs, with
                   and without a depth loss
  parallax         what makes the stereo branch use parallax: the stereo gain (IoU with
                   parallax minus with right = left) against baseline, schedule, image size,
                   disparity levels, texture, geometry, the disparity loss (`levers`)
  self_supervised  the stereo branch's depth signal: none (the paper), the self-supervised
                   photometric loss, the ground-truth disparity loss, the disparity loss on
                   a classical matcher's proxy (no label), proxy + photometric; stereo and
                   full

`PAPER` holds the paper's numbers; `PAPER_SETUP` the training setup of its CARLA rows, which
every results table states its own differences from (`condition.training_condition`).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from sbevnet_jax import geometry


@dataclasses.dataclass(frozen=True)
class Row:
  """One line of a study: `overrides` (dotted config paths -> values) on the base config.
  `kind` 'train' trains and evaluates; 'probe' probes the runs of `overrides`' config."""
  name: str
  overrides: Mapping[str, Any]
  kind: str = "train"


ABLATION_VARIANTS = ("stereo", "stereo+rgb_ipm", "stereo+feat_ipm", "full", "cmd", "ipm_unet",
                     "pseudo_lidar_unet", "pseudo_lidar_seg")
FRACTIONS = (0.1, 0.25, 0.5, 1.0)


def data_amount_row(fraction: float) -> str:
  """The data-amount study's row name of a training fraction (also its key in `PAPER`)."""
  return f"full, {int(fraction * 100)}% of the data"


def _variant(v: str, **more) -> dict:
  return {"model.variant": v, **more}


# The levers' reference point: the embedded default's rig and schedule (configs/synthetic.py; a
# test checks they agree), a 0.8 m baseline, with the ground-truth disparity loss as the depth
# signal the parallax study varies its rig under. The default itself trains on the matcher's
# proxy and the photometric loss: `levers(**DEPTH_SIGNALS["proxy + photometric loss"])`.
DEFAULT_LEVERS = dict(tx=0.8, max_disp=32, width=192, epochs=3, exact=False,
                      disparity_weight=1.0, disparity_key="disparity", photometric_weight=0.0,
                      texture=1.0, pitch_jitter=0.0)


def levers(variant: str = "stereo", **changes) -> dict:
  """Absolute overrides of everything the parallax study varies, `DEFAULT_LEVERS` with
  `changes` (so a row does not depend on the base config's values of them): the synthetic
  rig's baseline `tx` (m), the disparity range `max_disp` (px: max_disp/4 cost-volume
  levels), the image `width` (CARLA's field of view, the camera scaled, height 112/192 of
  it), the schedule (`epochs`), `exact` geometry, the `disparity_weight` of the disparity
  loss and the `disparity_key` it reads (the ground truth, or the matcher's proxy), the
  `photometric_weight` of the photometric loss, the `texture` amplitude of the rendered towns
  and the vehicle's `pitch_jitter` (horizon shift, with 0.1 m of bounce). Each distinct
  rendering gets its own dataset folder; the default's is data/synthetic."""
  unknown = set(changes) - set(DEFAULT_LEVERS)
  if unknown:
    raise KeyError(f"levers: unknown {sorted(unknown)}; known {sorted(DEFAULT_LEVERS)}")
  v = dict(DEFAULT_LEVERS, **changes)
  width = int(v["width"])
  height = int(round(width * 112 / 192 / 4)) * 4
  s = width / geometry.CARLA_IMAGE_SIZE[0]
  render_keys = ("tx", "max_disp", "width", "texture", "pitch_jitter")
  data = "data/synthetic"
  if any(v[k] != DEFAULT_LEVERS[k] for k in render_keys):
    data = (f"data/synthetic_tx{v['tx']:g}_d{v['max_disp']}_w{width}_tex{v['texture']:g}"
            + (f"_pitch{v['pitch_jitter']:g}" if v["pitch_jitter"] else ""))
  return {"model.variant": variant, "geometry.tx": float(v["tx"]),
          "geometry.max_disp": int(v["max_disp"]), "geometry.image_w": width,
          "geometry.image_h": height, "geometry.f": geometry.CARLA_CAMERA.f * s,
          "geometry.cx": width / 2,
          "geometry.cy": height / 2, "optim.num_epochs": int(v["epochs"]),
          "model.exact_geometry": bool(v["exact"]),
          "loss.disparity_weight": float(v["disparity_weight"]),
          "loss.photometric_weight": float(v["photometric_weight"]),
          "loss.disparity_key": str(v["disparity_key"]),
          "data.synthetic.texture": float(v["texture"]),
          "data.synthetic.pitch_jitter": float(v["pitch_jitter"]),
          "data.synthetic.height_jitter": 0.1 if v["pitch_jitter"] else 0.0,
          "data.dataset_json": f"{data}/dataset.json"}


CARLA_RIG = dict(tx=0.2, disparity_weight=0.0)  # CARLA's baseline, no depth loss (the paper)
PARALLAX = (
    Row("stereo, CARLA's rig (0.2 m, no disparity loss)", levers(**CARLA_RIG)),
    Row("full, CARLA's rig", levers("full", **CARLA_RIG)),
    Row("stereo, CARLA's rig, 10 epochs", levers(**CARLA_RIG, epochs=10)),
    Row("stereo, CARLA's rig, 320 px images", levers(**CARLA_RIG, width=320)),
    Row("stereo, CARLA's rig, 16 disparity levels", levers(**CARLA_RIG, max_disp=64)),
    Row("stereo, CARLA's rig, texture x2", levers(**CARLA_RIG, texture=2.0)),
    Row("stereo, CARLA's rig, exact geometry", levers(**CARLA_RIG, exact=True)),
    Row("stereo, CARLA's rig, disparity loss", levers(tx=0.2)),
    Row("stereo, 0.8 m baseline", levers(disparity_weight=0.0)),
    Row("stereo, 1.0 m baseline, 16 levels", levers(tx=1.0, max_disp=64, disparity_weight=0.0)),
    Row("stereo, 0.8 m, pitch and bounce", levers(disparity_weight=0.0, pitch_jitter=0.03)),
    Row("stereo, 0.8 m, pitch and bounce, disparity loss", levers(pitch_jitter=0.03)),
    Row("stereo, 0.8 m + disparity loss", levers()),
    Row("full, 0.8 m + disparity loss", levers("full")),
)


# Depth signals of the stereo branch at the default rig (0.8 m): none (the paper), the
# self-supervised photometric loss, the ground-truth disparity loss, and the disparity loss on
# a classical matcher's proxy (no label read), alone and with the photometric loss (the
# default).
PROXY = dict(disparity_key="proxy_disparity")
DEPTH_SIGNALS = {"no depth loss": dict(disparity_weight=0.0),
                 "photometric loss": dict(disparity_weight=0.0, photometric_weight=1.0),
                 "disparity loss": dict(),
                 "proxy disparity loss": dict(PROXY),
                 "proxy + photometric loss": dict(PROXY, photometric_weight=1.0)}
TEXTURE_X2_SIGNALS = ("no depth loss", "photometric loss")
SELF_SUPERVISED = tuple(
    Row(f"{v} ({name})", levers(v, **signal)) for v in ("stereo", "full")
    for name, signal in DEPTH_SIGNALS.items()) + tuple(
    Row(f"stereo ({name}, texture x2)", levers(texture=2.0, **DEPTH_SIGNALS[name]))
    for name in TEXTURE_X2_SIGNALS)


# Seeds a study runs when none are given: three, except the parallax study's levers, one seed
# each (its two default rows are the ablation's, with their three).
DEFAULT_SEEDS = {"parallax": (0,)}
SEEDS = (0, 1, 2)


STUDIES: dict[str, tuple[Row, ...]] = {
    "ablation": tuple(Row(v, _variant(v)) for v in ABLATION_VARIANTS),
    # Below 100% the authors' collapse check (after every epoch) is off: at 10% an epoch is 20
    # steps, too early to judge. It does not change a run that completes, so the 100% row
    # keeps it and is the ablation's `full`.
    "data_amount": tuple(Row(data_amount_row(f),
                             _variant("full", train_fraction=f,
                                      **({} if f == 1.0 else {"train.check_degenerate": False})))
                         for f in FRACTIONS),
    # The geometry and probe studies' label rows hold the depth signal at the ground-truth
    # disparity loss (`levers`), the condition they compare the geometry and the volumes under.
    "geometry": (Row("stereo", levers("stereo")),
                 Row("stereo + exact geometry", levers("stereo", exact=True)),
                 Row("full", levers("full")),
                 Row("full + exact geometry", levers("full", exact=True))),
    "probe": (Row("stereo", levers("stereo"), kind="probe"),
              Row("cmd", levers("cmd"), kind="probe"),
              Row("stereo, no disparity loss", levers("stereo", **DEPTH_SIGNALS["no depth loss"]),
                  kind="probe"),
              Row("cmd, no disparity loss", levers("cmd", **DEPTH_SIGNALS["no depth loss"]),
                  kind="probe"),
              Row("stereo, photometric loss", levers(**DEPTH_SIGNALS["photometric loss"]),
                  kind="probe"),
              Row("full, no disparity loss", levers("full", **DEPTH_SIGNALS["no depth loss"]),
                  kind="probe"),
              Row("full, photometric loss", levers("full", **DEPTH_SIGNALS["photometric loss"]),
                  kind="probe"),
              Row("full", levers("full"), kind="probe"),
              # the self_supervised study's texture x2 rows: does more texture give the
              # photometric loss's volume more depth?
              Row("stereo, no disparity loss, texture x2",
                  levers(texture=2.0, **DEPTH_SIGNALS["no depth loss"]), kind="probe"),
              Row("stereo, photometric loss, texture x2",
                  levers(texture=2.0, **DEPTH_SIGNALS["photometric loss"]), kind="probe"),
              # the self_supervised study's proxy rows: depth without a label
              *(Row(f"{v}, {name}", levers(v, **DEPTH_SIGNALS[name]), kind="probe")
                for v in ("stereo", "full")
                for name in ("proxy disparity loss", "proxy + photometric loss"))),
    "parallax": PARALLAX,
    "self_supervised": SELF_SUPERVISED,
}

# The paper's numbers (percent): CARLA (Table 1) and KITTI (Table 2), disparity probe 3-px
# error (Sec. 4.6.2) and data amount (Sec. 4.6.4). Rows the paper does not have are absent.
_P = lambda miou, road, sidewalk, car, building, vegetation: dict(
    miou=miou, iou=dict(road=road, sidewalk=sidewalk, car=car, building=building,
                        vegetation=vegetation))
PAPER = {
    "stereo": {"carla": _P(36.10, 64.74, 30.01, 39.76, 14.14, 31.85),
               "kitti": _P(50.01, 78.41, 40.16, 41.96, 30.45, 59.05),
               "probe_carla_bad3_pct": 7.92},
    "stereo+rgb_ipm": {"carla": _P(39.77, 65.01, 33.24, 47.88, 19.53, 33.20),
                       "kitti": _P(49.56, 78.37, 39.83, 42.47, 28.34, 58.80)},
    "stereo+feat_ipm": {"carla": _P(42.29, 71.29, 38.46, 51.97, 19.95, 29.79),
                        "kitti": _P(50.60, 80.16, 41.08, 43.64, 29.19, 58.92)},
    "full": {"carla": _P(44.36, 72.82, 40.69, 55.32, 20.78, 32.07),
             "kitti": _P(51.36, 80.23, 41.86, 42.81, 31.35, 59.43),
             "carla_ensemble": _P(47.92, 75.36, 44.25, 60.17, 24.47, 35.33),
             "kitti_ensemble": _P(53.85, 82.22, 45.70, 44.97, 34.54, 61.83),
             "ensemble_seeds": 8},
    "cmd": {"carla": _P(40.10, 69.07, 35.16, 45.45, 18.08, 32.71),
            "kitti": _P(50.73, 80.59, 41.67, 43.16, 29.13, 59.37),
            "probe_carla_bad3_pct": 6.84},
    "ipm_unet": {"carla": _P(32.30, 66.36, 32.77, 41.37, 5.78, 15.24),
                 "kitti": _P(34.93, 68.40, 26.65, 28.49, 4.53, 46.57)},
    "pseudo_lidar_unet": {"carla": _P(36.61, 63.55, 29.97, 45.64, 12.01, 31.87),
                          "kitti": _P(28.97, 61.83, 21.36, 5.55, 12.74, 43.38)},
    "pseudo_lidar_seg": {"carla": _P(25.63, 37.64, 25.44, 35.15, 13.50, 16.40),
                         "kitti": _P(18.69, 35.51, 14.56, 13.50, 12.64, 17.26)},
    "full, 10% of the data": {"carla": {"miou": 26.10}},
    "full, 100% of the data": {"carla": {"miou": 44.36}},
}


# The paper's CARLA training (configs/carla.py; a test checks they agree): the fields a results
# table states when its rows differ from them, with the paper's value.
PAPER_SETUP = {
    "data.dataset_json": "CARLA (the authors' data, 4000 training samples)",
    "geometry.tx": 0.2, "geometry.image_w": 512, "geometry.image_h": 288,
    "geometry.max_disp": 64, "geometry.n_hmap": 100, "optim.num_epochs": 20,
    "optim.batch_size": 3, "loss.disparity_weight": 0.0, "loss.photometric_weight": 0.0,
    "model.exact_geometry": False, "train_fraction": 1.0,
}
