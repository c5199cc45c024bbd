"""Running the authors' SBEVNet network from a checkout of their public repository, on a CPU.

Nothing of their code is copied here: `load_network(repo)` imports their
`sbevnet/models/network_sbevnet.py` (and the `submodule`, `unet`, `bev_costvol_utils` files
it imports relatively) from the checkout the user names, after installing these stand-ins (the
ones the parity fixture was made with), and nothing else:

  - `pytorch_propane.registry`: a `registry` whose `register_*(name)` decorators return
    their argument (the network file registers its class with it);
  - empty `skimage` (+ `.io`, `.transform`) and `cv2` modules (imported, never used);
  - `torch.Tensor.cuda` and `torch.nn.Module.cuda` return `self` (the code moves its grids
    and the cost volume to the GPU unconditionally).

The files are imported as the package `sbevnet_reference` (their `sbevnet/__init__.py`,
which pulls in pytorch_propane's trainer and the data loaders, is not executed). Also here:
the mapping from our config to their constructor arguments, and the refusal of configs their
network cannot represent (it has fixed widths).
"""
from __future__ import annotations

import importlib
import os
import sys
import types

REFERENCE_FILES = ("network_sbevnet.py", "submodule.py", "unet.py", "bev_costvol_utils.py")
PACKAGE = "sbevnet_reference"
REPO_HINT = ("a checkout of github.com/divamgupta/sbevnet-stereo-layout-estimation "
             "(the folder that holds sbevnet/models/network_sbevnet.py)")

# Widths and depths hard-coded in the authors' network (= our base config's model section).
REFERENCE_WIDTHS = {
    "backbone_widths": (32, 32, 64, 128, 128), "backbone_blocks": (3, 16, 3, 3),
    "spp_pools": (64, 32, 16, 8), "spp_channels": 32, "lastconv_channels": 128,
    "feat_channels": 32, "refine_channels": 32, "refine_blocks": 4, "bev_channels": 256,
    "unet_widths": (64, 128, 256, 512, 512), "head_res_blocks": 3,
}
# our variant -> (do_ipm_rgb, do_ipm_feats) of their constructor
VARIANT_FLAGS = {"stereo": (False, False), "stereo+rgb_ipm": (True, False),
                 "stereo+feat_ipm": (False, True), "full": (True, True)}


class ReferenceError(RuntimeError):
  """The reference cannot be loaded or cannot run this config (message says which and why)."""


def models_dir(repo: str) -> str:
  return os.path.join(os.path.abspath(repo), "sbevnet", "models")


def missing_files(repo: str) -> list[str]:
  """Reference files absent from `repo` (all four needed)."""
  d = models_dir(repo)
  return [os.path.join(d, f) for f in REFERENCE_FILES if not os.path.isfile(os.path.join(d, f))]


class _Registry:
  """Stand-in for pytorch_propane's registry: every `register_*` is a no-op decorator."""

  def __getattr__(self, name: str):
    if not name.startswith("register_"):
      raise AttributeError(name)

    def register(*_args, **_kwargs):
      return lambda obj: obj
    return register


def _module(name: str, **attrs) -> types.ModuleType:
  mod = types.ModuleType(name)
  mod.__dict__.update(attrs)
  return mod


def install_shims() -> None:
  """Puts the stand-ins into sys.modules and makes `.cuda()` a no-op (idempotent)."""
  import torch
  propane = _module("pytorch_propane", __path__=[])
  registry_mod = _module("pytorch_propane.registry", registry=_Registry())
  propane.registry = registry_mod
  skimage = _module("skimage", __path__=[])
  skimage.io = _module("skimage.io")
  skimage.transform = _module("skimage.transform")
  sys.modules.update({"pytorch_propane": propane, "pytorch_propane.registry": registry_mod,
                      "skimage": skimage, "skimage.io": skimage.io,
                      "skimage.transform": skimage.transform, "cv2": _module("cv2")})
  torch.Tensor.cuda = lambda self, *a, **k: self
  torch.nn.Module.cuda = lambda self, *a, **k: self


def load_network(repo: str) -> types.ModuleType:
  """Their `network_sbevnet` module, imported from `repo` with the shims installed."""
  missing = missing_files(repo)
  if missing:
    raise ReferenceError(f"--reference_repo={repo!r}: not {REPO_HINT}; missing "
                         + ", ".join(missing))
  install_shims()
  if PACKAGE not in sys.modules:
    pkg = _module(PACKAGE, __path__=[models_dir(repo)], __package__=PACKAGE)
    sys.modules[PACKAGE] = pkg
  try:
    return importlib.import_module(f"{PACKAGE}.network_sbevnet")
  except ImportError as e:
    raise ReferenceError(f"--reference_repo={repo!r}: importing its network_sbevnet.py failed "
                         f"({type(e).__name__}: {e}); it needs torch and torchgeometry "
                         "(pip install -e '.[reference]')") from e


def check_config(config) -> None:
  """Refuses configs the authors' network cannot be built for (fixed widths, size limits)."""
  m, g = config.model, config.geometry
  if m.variant not in VARIANT_FLAGS:
    raise ReferenceError(f"config model.variant={m.variant!r}: the authors' network has only "
                         f"the variants {tuple(VARIANT_FLAGS)}")
  for field, want in REFERENCE_WIDTHS.items():
    got = m[field]
    got = tuple(got) if isinstance(got, (list, tuple)) else got
    if got != want:
      raise ReferenceError(f"config model.{field}={got!r}: the authors' network has {want!r} "
                           "built in, so the two would not be the same network")
  if m.reduce_mode not in ("concat", "sum"):
    raise ReferenceError(f"config model.reduce_mode={m.reduce_mode!r}: not 'concat' or 'sum'")
  if m.get("exact_geometry", False):
    raise ReferenceError("config model.exact_geometry=True: the authors' network has the "
                         "reference sampling quirks; compare with exact_geometry=False")
  if m.get("disparity_weight", 0.0) or config.loss.get("disparity_weight", 0.0):
    raise ReferenceError(f"config loss.disparity_weight={config.loss.disparity_weight}: the "
                         "authors' network has no disparity head")
  for name in ("image_h", "image_w"):
    if g[name] < 4 * max(m.spp_pools):
      raise ReferenceError(f"config geometry.{name}={g[name]}: the authors' {max(m.spp_pools)}-"
                           f"pixel pyramid pool needs feature maps of at least that size, i.e. "
                           f"images of at least {4 * max(m.spp_pools)} px")
  if g.n_hmap != 100 and g.n_hmap % 16:
    raise ReferenceError(f"config geometry.n_hmap={g.n_hmap}: the authors' U-Net needs a "
                         "multiple of 16 (or exactly 100)")


def network_args(config) -> dict:
  """Their `SBEVNet(**args)` for our config (after `check_config`)."""
  g, m = config.geometry, config.model
  do_rgb, do_feats = VARIANT_FLAGS[m.variant]
  return dict(image_w=int(g.image_w), image_h=int(g.image_h), xmin=float(g.xmin),
              xmax=float(g.xmax), ymin=float(g.ymin), ymax=float(g.ymax),
              n_hmap=int(g.n_hmap), max_disp=int(g.max_disp), cx=float(g.cx), cy=float(g.cy),
              f=float(g.f), tx=float(g.tx), camera_ext_x=float(g.camera_ext_x),
              camera_ext_y=float(g.camera_ext_y), n_classes_seg=int(m.n_classes),
              do_ipm_rgb=do_rgb, do_ipm_feats=do_feats, fixed_cam_confs=bool(g.fixed_cam),
              reduce_mode=str(m.reduce_mode))
