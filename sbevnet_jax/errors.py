"""The project's "bad input" exceptions: one base class that every command-line tool turns
into a short message on stderr and exit status 2 (`cli.run`), never a traceback.

    UserInputError (ValueError)
      ConfigError          a config that cannot be loaded or that the network / devices cannot
                           take (config_lib, models.validate_spec, validate.check_config)
      DatasetError         a dataset problem, located: split[index] key: file: reason
                           (data/authors_format.py)
      CameraError          a camera or calibration the checkpoint cannot use (predict/cameras.py)
      ShardingError        a batch the devices cannot split (sharding.py)
      CheckpointError      a missing, empty, truncated or foreign run directory, ensemble
                           members that disagree (checkpoints.py, eval_runs.py)
        CheckpointNotFoundError  nothing there (also a FileNotFoundError)
        CheckpointSaveError  a save that failed (disk full, ...): the previous step is intact
      InputFileError       an image pair, weights file or other file the user handed us
                           (predict/runner.py, convert_torch.py); also a FileNotFoundError
      ExportError, FixtureError  (predict/export.py, parity.py)

Only these are caught: anything else is a bug and keeps its traceback. A message must say
what is wrong, where (file, field, value) and, when there is one, what would work.
"""
from __future__ import annotations


class UserInputError(ValueError):
  """Something the user handed us cannot be used; the message says what, where and why."""


class ConfigError(UserInputError):
  """A config that cannot be loaded or used; the message names the field, the value and what
  would work."""


class CheckpointError(UserInputError):
  """A run directory or checkpoint that cannot be read or used; the message names the path."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
  """No run directory, no config.json or no complete checkpoint where one was named."""


class CheckpointSaveError(CheckpointError):
  """A checkpoint save that failed (e.g. the disk is full); the previous step is intact."""


class InputFileError(UserInputError, FileNotFoundError):
  """A file the user named that is missing, unreadable or unusable (an image, a weights file);
  also a FileNotFoundError, so callers that catch that keep working."""

