"""The training condition every results table is headed by: where a study's base config
differs from the paper's CARLA setup (`PAPER_SETUP`), and each row's own changes from the base,
as the field -> {ours, paper} values and the sentences the tables print."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sbevnet_jax import config_lib
from sbevnet_jax.studies.rows import PAPER, PAPER_SETUP

_WIDTHS = ("backbone_widths", "backbone_blocks", "spp_channels", "lastconv_channels",
           "feat_channels", "refine_channels", "refine_blocks", "bev_channels", "unet_widths",
           "head_res_blocks")
_LABELS = {"data.dataset_json": "data", "geometry.tx": "stereo baseline (m)",
           "image": "image size", "geometry.max_disp": "disparity range (px)",
           "geometry.n_hmap": "BEV cells per side", "loss.disparity_weight":
           "disparity loss weight", "loss.disparity_key": "disparity loss target",
           "loss.photometric_weight":
           "photometric loss weight", "optim.num_epochs": "epochs",
           "optim.batch_size": "batch size", "model": "widths",
           "model.exact_geometry": "exact geometry", "train_fraction": "training data used"}


_at = config_lib.get_path


def _data_text(c: Mapping) -> str:
  syn = _at(c, "data.synthetic") or {}
  if not syn:
    return str(_at(c, "data.dataset_json", ""))
  extras = [f"texture x{syn['texture']:g}"] if syn.get("texture", 1.0) != 1.0 else []
  if syn.get("pitch_jitter"):
    extras.append(f"pitch jitter {syn['pitch_jitter']:g} rad")
  return (f"synthetic towns ({syn.get('num_train')} train / {syn.get('num_test')} test samples"
          + "".join(f", {e}" for e in extras) + ")")


def _target_text(weight: float, key: str = "disparity") -> str:
  """What a disparity loss of `weight` on the batch key `key` reads: none (weight 0), the
  ground truth or the matcher's proxy."""
  if not weight:
    return "none"
  return "ground truth" if key == "disparity" else "a classical matcher's proxy (no label)"


def _widths_text(m: Mapping) -> str:
  ref = config_lib.base_config().model
  if all(list(_as_tuple(m.get(k))) == list(_as_tuple(ref[k])) for k in _WIDTHS):
    return "the reference's"
  return (f"reduced (backbone {tuple(m['backbone_widths'])}, BEV {m['bev_channels']} channels, "
          f"U-Net {tuple(m['unet_widths'])})")


def _as_tuple(v) -> tuple:
  return tuple(v) if isinstance(v, (list, tuple)) else (v,)


def _readable(config: Any) -> tuple[dict, dict]:
  """(ours, the paper's) readable values of every `_LABELS` field of a training config."""
  c = config.to_dict() if hasattr(config, "to_dict") else dict(config)
  ours = {"data.dataset_json": _data_text(c),
          "image": f"{_at(c, 'geometry.image_w')}x{_at(c, 'geometry.image_h')}",
          "model": _widths_text(c.get("model", {})), "loss.disparity_key": _target_text(
              _at(c, "loss.disparity_weight", 0.0), _at(c, "loss.disparity_key", "disparity"))}
  paper = {"data.dataset_json": PAPER_SETUP["data.dataset_json"],
           "image": f"{PAPER_SETUP['geometry.image_w']}x{PAPER_SETUP['geometry.image_h']}",
           "model": "the reference's",
           "loss.disparity_key": _target_text(PAPER_SETUP["loss.disparity_weight"])}
  for path in ("geometry.tx", "geometry.max_disp", "geometry.n_hmap", "loss.disparity_weight",
               "loss.photometric_weight", "optim.num_epochs", "optim.batch_size",
               "model.exact_geometry", "train_fraction"):
    ours[path], paper[path] = _at(c, path, PAPER_SETUP[path]), PAPER_SETUP[path]
  return ours, paper


def training_condition(config: Any) -> dict:
  """Where a training config differs from the paper's CARLA setup (`PAPER_SETUP`): field ->
  {'ours', 'paper'} (readable values), in a fixed order. `config`: a ConfigDict or its dict."""
  ours, paper = _readable(config)
  return {k: {"ours": ours[k], "paper": paper[k]} for k in _LABELS if ours[k] != paper[k]}


def study_condition(base: Any, row_configs: Mapping[str, Any]) -> tuple[dict, dict[str, dict]]:
  """(`training_condition` of the study's base config, row name -> {field: value} where that
  row's training config differs from the base) over a study's rows (name -> config)."""
  ref, _ = _readable(base)
  rows = {}
  for name, c in row_configs.items():
    ours, _ = _readable(c)
    rows[name] = {k: ours[k] for k in _LABELS if ours[k] != ref[k]}
  return training_condition(base), rows


def _fmt(v: Any) -> str:
  if isinstance(v, bool):
    return "on" if v else "off"
  return f"{v:g}" if isinstance(v, float) else str(v)


def base_condition_text(condition: Mapping) -> str:
  """Where a study's base config differs from the paper's CARLA setup, as a phrase."""
  parts = [f"{_LABELS[k]} {_fmt(v['ours'])} (paper: {_fmt(v['paper'])})"
           for k, v in condition.get("common", {}).items()]
  return "; ".join(parts) if parts else "nothing"


def rows_condition_text(condition: Mapping) -> str:
  """The rows' own differences from the base, as a sentence ("" when none differs)."""
  rows = {n: d for n, d in condition.get("rows", {}).items() if d}
  if not rows:
    return ""
  return "Rows that differ from the base: " + "; ".join(
      f"*{n}*: " + ", ".join(f"{_LABELS[k]} {_fmt(v)}" for k, v in d.items())
      for n, d in rows.items()) + "."


def condition_text(condition: Mapping) -> str:
  """One paragraph: the training condition of a results file (`results['condition']`)."""
  text = ("**Training condition.** Every row is the study's base config except where its "
          "name (and the list below) says otherwise; the base differs from the paper's CARLA "
          "setup in: " + base_condition_text(condition) + ".")
  rows = rows_condition_text(condition)
  return text + (" " + rows if rows else "")


def depth_signal(results: Mapping, name: str) -> str:
  """What supervised row `name`'s cost volume, from the results' training condition:
  'ground-truth disparity loss' or 'proxy disparity loss', 'photometric loss' (joined by ' + '
  when both weigh) or 'no depth loss'."""
  cond = results.get("condition") or {}
  weights = {k: v.get("ours") for k, v in cond.get("common", {}).items()
             if k in ("loss.disparity_weight", "loss.photometric_weight")}
  weights.update(cond.get("rows", {}).get(name, {}))
  row = next((r for r in results.get("rows", []) if r["name"] == name), {})
  proxy = row.get("overrides", {}).get("loss.disparity_key") == "proxy_disparity"
  on = [label for key, label in (("loss.disparity_weight",
                                  "proxy disparity loss" if proxy
                                  else "ground-truth disparity loss"),
                                 ("loss.photometric_weight", "photometric loss"))
        if float(weights.get(key) or 0) > 0]
  return " + ".join(on) or "no depth loss"


def paper_probe_error(results: Mapping, row: Mapping, paper: Mapping = PAPER) -> float | None:
  """The paper's CARLA probe 3-px error (%) of a probed row's variant
  (`paper[variant]['probe_carla_bad3_pct']`), where the row was trained as the paper trained (no
  depth loss; the paper's volumes learnt from the BEV loss only), else None."""
  if depth_signal(results, row["name"]) != "no depth loss":
    return None
  variant = row.get("overrides", {}).get("model.variant", row["name"])
  return paper.get(variant, {}).get("probe_carla_bad3_pct")
