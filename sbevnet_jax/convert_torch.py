"""Converts the authors' PyTorch weights into a run directory that evaluate.py can load.

usage:
  python -m sbevnet_jax.convert_torch IN.pth OUT_DIR [--config configs/carla.py[:ARG]]

IN.pth may be a bare state_dict or one nested under a key (`state_dict`, `model`, ...), with or
without `module.` prefixes (DataParallel). Needs torch (`pip install -e .[torch]`) only to
unpickle the file; an `.npz` of the same names works without torch. The model configuration
comes from `--config` (default configs/carla.py); names or shapes that do not match it are
refused with the first offenders listed.
"""
from __future__ import annotations

import os
import sys

import numpy as np
from absl import flags

from sbevnet_jax import checkpoints, cli, config_lib, models
from sbevnet_jax.models import torch_port

FLAGS = flags.FlagValues()
flags.DEFINE_string("config", "configs/carla.py", "model config: configs/x.py[:arg] or a run "
                    "directory (config_lib.load_config)", flag_values=FLAGS)


def load_state_dict(path: str) -> dict:
  """{name: numpy array} from a .pth/.pt (torch) or .npz file."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no such file")
  if path.endswith(".npz"):
    with np.load(path) as z:
      return {k: z[k] for k in z.files}
  try:
    import torch  # noqa: PLC0415  (optional dependency, needed only for .pth files)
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
  """The Flax variables of `state` (refused with the offending names when they do not fit the
  config's model), saved as an inference run directory in `out_dir`."""
  model = models.build_model(config)
  template = models.variable_shapes(model)
  variables = torch_port.torch_to_flax(state, template)
  checkpoints.save_for_inference(out_dir, config, variables)
  return variables


def main(argv) -> int:
  """`python -m sbevnet_jax.convert_torch IN.pth OUT_DIR [--config ...]`; 0 on success."""
  if len(argv) != 3:
    print(f"expected IN.pth and OUT_DIR, got {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  weights, out_dir = argv[1:]
  try:
    config = config_lib.load_config(FLAGS.config)
    state = load_state_dict(weights)
    convert(state, config, out_dir)
  except config_lib.ConfigError as e:
    print(f"error: --config: {e}", file=sys.stderr)
    return 2
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {weights}: {e}", file=sys.stderr)
    return 2
  print(f"wrote {out_dir} ({config.name}, variant {config.model.variant})")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
