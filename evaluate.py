"""Evaluates checkpoints with the authors' masked-IoU protocol; several = a seed ensemble.

usage:
  python evaluate.py --checkpoint runs/synthetic/ckpt_0 [--split test] [--out OUT_DIR]
                     [--save_predictions] [--num_panels 8] [--dataset_json PATH]
  python evaluate.py --ensemble runs/synthetic/ckpt_*            # several run directories
  python evaluate.py --ensemble=runs/carla/ckpt_0,runs/carla/ckpt_1 --parallax_control

Each run directory comes from train.py or the torch converter (`save_for_inference`); the
model is rebuilt from its config.json. Writes table.md, metrics.json,
distance_curves.{json,png} (and predictions/, panels/, legend.png) to OUT_DIR (default:
DIR/../eval_<split>, DIR the first run directory). See docs/evaluation.md.
"""
from sbevnet_jax import host_malloc

if __name__ == "__main__":           # run, not imported (tests import the module)
  host_malloc.reexec_with_tcmalloc()   # before jax is imported: see host_malloc

from absl import app, flags

from sbevnet_jax import cli, eval_lib, eval_runs

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("checkpoint", None, "run directory to evaluate (train.py's, or one written "
                    "by checkpoints.save_for_inference); --ensemble for several", **_F)
flags.DEFINE_list("ensemble", None, "run directories of a seed ensemble (each scored, then "
                  "their mean probabilities); a quoted glob is expanded", **_F)
flags.DEFINE_string("split", "test", "dataset.json split to evaluate", **_F)
flags.DEFINE_string("out", None, "output directory (default: <first run directory>/../"
                    "eval_<split>)", **_F)
cli.DEFINE_dataset_json("dataset.json to read (default: the saved config's data.dataset_json)",
                        FLAGS)
flags.DEFINE_integer("batch_size", None, "eval batch size (default: config.eval.batch_size)",
                     **_F)
flags.DEFINE_boolean("save_predictions", False, "write per-sample PNGs and panels", **_F)
flags.DEFINE_integer("num_panels", 8, "side-by-side panels for the first N samples", **_F)
flags.DEFINE_integer("max_samples", None, "evaluate only the first N samples (default: all)",
                     **_F)
flags.DEFINE_integer("step", None, "checkpoint step (default: the latest)", **_F)
flags.DEFINE_boolean("parallax_control", False, "also score every stereo model with the right "
                     "image replaced by the left one and report the stereo gain", **_F)


def run_dirs_from_flags() -> list[str]:
  """The run directories to evaluate: --checkpoint DIR or --ensemble DIR [DIR ...]."""
  if bool(FLAGS.checkpoint) == bool(FLAGS.ensemble):
    raise app.UsageError("give --checkpoint DIR (one run directory) or --ensemble DIR [DIR ...] "
                         "(several)")
  return [FLAGS.checkpoint] if FLAGS.checkpoint else list(FLAGS.ensemble)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  rep = eval_runs.evaluate_run_dirs(
      run_dirs_from_flags(), split=FLAGS.split, out_dir=FLAGS.out, dataset_json=FLAGS.dataset_json,
      batch_size=FLAGS.batch_size, save_predictions=FLAGS.save_predictions,
      num_panels=FLAGS.num_panels, max_samples=FLAGS.max_samples, step=FLAGS.step,
      parallax_control=FLAGS.parallax_control)
  print(eval_lib.markdown_table(rep))
  print(f"{rep['frames']} frames in {rep['seconds']:.1f} s: {rep['frames_per_s']:.2f} frames/s "
        f"({len(rep['members'])} model(s) on {rep['devices']} device(s), compile excluded)")
  for key, path in rep["outputs"].items():
    if not isinstance(path, str):                 # the list of panels
      path = ", ".join(path[:2]) + (f" (+{len(path) - 2} more)" if len(path) > 2 else "")
    print(f"{key}: {path}")


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
