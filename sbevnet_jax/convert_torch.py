"""Converts the authors' PyTorch weights into a run directory that evaluate.py can load.

usage:
  python -m sbevnet_jax.convert_torch --checkpoint IN.pth --out OUT_DIR
      [--config configs/carla.py[:ARG]]

OUT_DIR becomes a run directory (`checkpoints.save_for_inference`). IN.pth may be a bare
state_dict or one nested under a key (`state_dict`, `model`, ...), with or without `module.`
prefixes (DataParallel). Needs torch (`pip install -e .[torch]`) only to
unpickle the file; an `.npz` of the same names works without torch. The model configuration
comes from `--config` (default configs/carla.py); names or shapes that do not match it are
refused with the first offenders listed.

Security: a .pth file is a pickle, and unpickling can run any code the file's author put in
it. It is read with `torch.load(..., weights_only=True)`, which only rebuilds tensors and
plain containers; a file that needs more (pickled classes, e.g. a whole saved model or an
optimizer object) is refused with an explanation. `--trust_pickle` loads such a file the old,
unrestricted way: only for files from a source you trust. .npz files are read with
`allow_pickle=False`.
"""
from __future__ import annotations

import os
import pickle
import re
import zipfile

import numpy as np
from absl import app, flags

from sbevnet_jax import checkpoints, cli, config_lib, errors, models
from sbevnet_jax.models import torch_port

FLAGS = flags.FlagValues()
flags.DEFINE_string("checkpoint", None, "the authors' PyTorch checkpoint: a .pth/.pt file (a "
                    "state_dict, possibly nested or DataParallel-prefixed) or an .npz of the same "
                    "names; required", flag_values=FLAGS)
flags.DEFINE_string("out", None, "run directory to write (checkpoints.save_for_inference); "
                    "required", flag_values=FLAGS)
flags.DEFINE_string("config", "configs/carla.py", "model config: configs/x.py[:arg] or a run "
                    "directory (config_lib.load_config)", flag_values=FLAGS)
flags.DEFINE_boolean("trust_pickle", False, "load a .pth file that torch's safe loader "
                     "(weights_only=True) refuses with full unpickling, which can execute code "
                     "embedded in the file: only for files from a source you trust",
                     flag_values=FLAGS)


def load_state_dict(path: str, *, trust_pickle: bool = False) -> dict:
  """{name: numpy array} from a .pth/.pt (torch) or .npz file.

  A .pth is read with `torch.load(weights_only=True)` (tensors and containers only); one that
  needs arbitrary unpickling raises `errors.InputFileError` explaining the risk, unless
  `trust_pickle` (then `weights_only=False`: code in the file runs)."""
  if not os.path.exists(path):
    raise errors.InputFileError(f"{path}: no such file")
  if not os.path.isfile(path) or os.path.getsize(path) == 0:
    raise errors.InputFileError(f"{path}: not a weights file (empty or not a file)")
  if path.endswith(".npz"):
    try:
      with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
      raise errors.InputFileError(
          f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
  try:
    import torch
  except ImportError as e:
    raise errors.InputFileError(f"{path}: reading a PyTorch file needs torch; install it with "
                                "`pip install -e .[torch]` (or save the state_dict as .npz)") from e
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except pickle.UnpicklingError as e:
    if not trust_pickle:
      found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(e))
      what = (f"the Python object {found.group(1)}" if found else "Python objects besides tensors")
      raise errors.InputFileError(
          f"{path}: refused: the file holds {what}, which torch's safe loader "
          "(weights_only=True) does not rebuild. Unpickling it fully would run whatever code "
          "its author put in it. If you trust where it comes from, rerun with --trust_pickle; "
          "better, load it once in a trusted environment and save only the state_dict "
          "(torch.save(model.state_dict(), ...)) or an .npz") from None
    obj = _load_trusted(torch, path)
  except (RuntimeError, EOFError, OSError, ValueError) as e:
    raise errors.InputFileError(f"{path}: not a readable PyTorch file ({type(e).__name__}: "
                                f"{' '.join(str(e).split())[:300]})") from None
  return _to_numpy(obj)


def _load_trusted(torch, path: str):
  """The unrestricted load behind --trust_pickle (runs code in the file)."""
  try:
    return torch.load(path, map_location="cpu", weights_only=False)
  except Exception as e:  # noqa: BLE001  (any error of a foreign pickle is the file's)
    raise errors.InputFileError(f"{path}: could not be loaded even with --trust_pickle "
                                f"({type(e).__name__}: {e})") from None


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
  """`python -m sbevnet_jax.convert_torch --checkpoint IN.pth --out OUT_DIR [--config ...]`; 0
  on success."""
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not (FLAGS.checkpoint and FLAGS.out):
    raise app.UsageError("give --checkpoint IN.pth (the authors' weights) and --out OUT_DIR")
  weights, out_dir = FLAGS.checkpoint, FLAGS.out
  config = config_lib.load_config(FLAGS.config)
  state = load_state_dict(weights, trust_pickle=FLAGS.trust_pickle)
  try:
    convert(state, config, out_dir)
  except errors.UserInputError:
    raise
  except ValueError as e:                         # torch_port: names or shapes that do not fit
    raise errors.InputFileError(f"{weights}: {e}") from e
  print(f"wrote {out_dir} ({config.name}, variant {config.model.variant})")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
