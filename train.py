"""Trains SBEVNet: `python train.py --config=configs/synthetic.py [--workdir=DIR]`.

usage:
  python train.py                                   # the embedded synthetic default
  python train.py --config=configs/carla.py --config.seed=3 --config.model.variant=cmd
  python train.py --config=configs/synthetic.py:smoke
  python train.py --config=runs/synthetic/ckpt_0    # a run directory: its saved config

The default workdir is `<config.workdir_root>/<config.name>/ckpt_<config.seed>`; running the same
command again resumes from its latest checkpoint. See docs/training.md.

One run per workdir: a start into a workdir another training holds is refused, naming its host
and process id. A resume whose config changes what is trained (seed, model, geometry, loss,
optimiser, dataset) is refused naming the fields, unless --accept_changes names each of them
(recorded in WORKDIR/config_changes.json); more epochs extend the run. SIGTERM or SIGINT saves
the step in flight and exits with status 143 (SIGTERM) or 130 (SIGINT); the same command
resumes from it. See docs/reliability.md.
"""
from sbevnet_jax import host_malloc

if __name__ == "__main__":           # run, not imported (tests import the module)
  host_malloc.reexec_with_tcmalloc()   # before jax is imported: see host_malloc

from absl import app, flags, logging

from sbevnet_jax import cli, preemption, sharding, training

FLAGS = flags.FlagValues()
_CONFIG = cli.DEFINE_config("config", "configs/synthetic.py", "training config: a config file "
                            "(configs/NAME.py[:ARG]) or a run directory; override any field "
                            "with --config.section.field=value", flag_values=FLAGS)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (default: <workdir_root>/<name>/"
                               "ckpt_<seed>); an existing one is resumed", flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json to train and evaluate on (default: the config's "
                        "data.dataset_json)", FLAGS, config="config")
_ACCEPT = flags.DEFINE_list("accept_changes", [], "config fields (e.g. optim.lr,seed) whose "
                            "change a resume accepts although it changes what is trained "
                            "(recorded in WORKDIR/config_changes.json); a resume that changes "
                            "a field not named here is refused", flag_values=FLAGS)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  sharding.maybe_initialize_distributed()   # before anything touches a device
  logging.set_verbosity(logging.INFO)
  # Orbax logs every save at INFO; keep its warnings only.
  logging.get_absl_handler().addFilter(
      lambda r: r.levelno >= logging.converter.STANDARD_WARNING or "orbax" not in r.pathname)
  try:
    result = training.train_and_evaluate(_CONFIG.value, _WORKDIR.value,
                                          accept_changes=_ACCEPT.value)
  except preemption.Preempted as e:    # the step is saved; the log line says how to resume
    return e.code
  finally:
    preemption.ignore_from_now()       # the run has ended: a late signal changes nothing
  summary = " ".join(f"{k} {100 * v:.2f}%" for k, v in result.items()
                     if k.startswith(("miou", "iou/")))
  print(f"done: step {result['step']} in {result['wall_s']:.0f} s, {summary}; "
        f"checkpoint in {result['run_dir']}")


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
