"""Convert the authors' PyTorch weights into a run directory that evaluate.py can load.

    python -m sbevnet_jax.convert_torch IN.pth OUT_DIR [--config configs/carla.py[:ARG]]

IN.pth may be a bare state_dict or one nested under a key (`state_dict`, `model`, ...), with or
without `module.` prefixes (DataParallel). Needs torch (`pip install -e .[torch]`) only to
unpickle the file; an `.npz` of the same names works without torch. The model configuration
comes from `--config` (default configs/carla.py); names or shapes that do not match it are
refused with the first offenders listed.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from sbevnet_jax import config_lib


def load_state_dict(path: str) -> dict:
  """{name: numpy array} from a .pth/.pt (torch) or .npz file."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no such file")
  if path.endswith(".npz"):
    with np.load(path) as z:
      return {k: z[k] for k in z.files}
  try:
    import torch
  except ImportError as e:
    raise SystemExit(f"{path}: reading a PyTorch file needs torch; install it with "
                     "`pip install -e .[torch]` (or save the state_dict as .npz)") from e
  obj = torch.load(path, map_location="cpu", weights_only=False)
  return _to_numpy(obj)


def _to_numpy(obj):
  if hasattr(obj, "detach"):
    return obj.detach().cpu().numpy()
  if isinstance(obj, dict):
    return {k: _to_numpy(v) for k, v in obj.items()}
  return obj


def convert(state: dict, config, out_dir: str) -> dict:
  from sbevnet_jax import checkpoints, models
  from sbevnet_jax.models import torch_port
  model = models.build_model(config)
  template = models.variable_shapes(model)
  variables = torch_port.torch_to_flax(state, template)
  checkpoints.save_for_inference(out_dir, config, variables)
  return variables


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m sbevnet_jax.convert_torch", description=__doc__.split("\n")[1])
  p.add_argument("weights", help="IN.pth (torch) or .npz state_dict")
  p.add_argument("out_dir", help="run directory to write (config.json + checkpoints/)")
  p.add_argument("--config", default="configs/carla.py", help="model config, e.g. configs/kitti.py")
  args = p.parse_args(argv)
  config = config_lib.load_config(args.config)
  try:
    state = load_state_dict(args.weights)
    convert(state, config, args.out_dir)
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {args.weights}: {e}", file=sys.stderr)
    return 2
  print(f"wrote {args.out_dir} ({config.name}, variant {config.model.variant})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
