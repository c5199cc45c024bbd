"""Predicts bird's-eye-view layouts of your own stereo pairs with a checkpoint.

usage:
  python predict.py --checkpoint runs/synthetic/ckpt_0 --left L.png --right R.png [--out DIR]
  python predict.py --checkpoint DIR --left_dir seq/left --right_dir seq/right   # + sequence.gif
  python predict.py --checkpoint DIR --left L.png --right R.png --camera 721.5,609.6,172.9,0.54 \\
      --camera_height 1.65 [--pitch 2]
  python predict.py --checkpoint DIR --left L.png --right R.png --calib calib/000000.txt

The camera is the checkpoint's unless --camera (f,cx,cy,tx in the given images' pixels) or
--calib (KITTI P2/P3) is given. Writes per frame NAME_ids.png (the class ids, one pixel per
cell in the top view of NAME_layout.png; a paletted PNG, so it shows the layout's colours),
NAME_layout.png (colourised top view + legend), NAME_panel.png, and for a folder
sequence.gif. See docs/predict.md; the runner is sbevnet_jax/predict/runner.py.
"""
from sbevnet_jax import host_malloc

if __name__ == "__main__":           # run, not imported (tests import the module)
  host_malloc.reexec_with_tcmalloc()   # before jax is imported: see host_malloc

from absl import app, flags, logging

from sbevnet_jax import cli
from sbevnet_jax.predict import runner

# Own FlagValues: this module imports next to evaluate.py (which defines --out and --step too).
FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("checkpoint", None, "run directory (train.py or save_for_inference); "
                    "required", **_F)
flags.DEFINE_string("left", None, "left image of one stereo pair", **_F)
flags.DEFINE_string("right", None, "right image of one stereo pair", **_F)
flags.DEFINE_string("left_dir", None, "folder of left images (paired by sorted file name)", **_F)
flags.DEFINE_string("right_dir", None, "folder of right images", **_F)
flags.DEFINE_string("out", "out/predict", "output directory", **_F)
flags.DEFINE_string("camera", None, "f,cx,cy,tx (px, px, px, m) in the given images' pixels "
                    "(default: the checkpoint's camera)", **_F)
flags.DEFINE_string("calib", None, "KITTI-style calibration file (P2, P3) instead of --camera",
                    **_F)
flags.DEFINE_float("camera_height", None, "metres above a flat ground (default: the "
                   "checkpoint's geometry.camera_height)", **_F)
flags.DEFINE_float("pitch", 0.0, "camera pitch down, degrees", **_F)
flags.DEFINE_enum("ipm", "auto", ["auto", "compute"], "auto: use a precomputed IPM stored next "
                  "to the images (authors' layout) when there is one; compute: always compute "
                  "(variants that read no IPM, stereo and cmd, get none)", **_F)
flags.DEFINE_enum("resize", "crop", ["crop", "stretch"], "images of another aspect ratio: crop "
                  "= centre crop to it, then resize; stretch = resize the whole image (fy != fx)",
                  **_F)
flags.DEFINE_integer("step", None, "checkpoint step (default: the latest)", **_F)
flags.DEFINE_integer("max_frames", None, "predict only the first N pairs of the folders "
                     "(default: all)", **_F)
flags.DEFINE_float("gif_fps", 4.0, "frames per second of sequence.gif", **_F)
flags.DEFINE_boolean("save_probs", False, "also write NAME_probs.npy (float16 [N, N, C])", **_F)


def pairs_from_flags() -> tuple[list[tuple[str, str]], bool]:
  """The (left, right) pairs to predict and whether they come from folders."""
  if not FLAGS.checkpoint:
    raise app.UsageError("--checkpoint DIR is required")
  if bool(FLAGS.left) != bool(FLAGS.right) or bool(FLAGS.left_dir) != bool(FLAGS.right_dir):
    raise app.UsageError("give --left with --right, or --left_dir with --right_dir")
  if bool(FLAGS.left) == bool(FLAGS.left_dir):
    raise app.UsageError("give one pair (--left, --right) or two folders (--left_dir, --right_dir)")
  if FLAGS.left:
    return [(FLAGS.left, FLAGS.right)], False
  return runner.pair_folders(FLAGS.left_dir, FLAGS.right_dir)[:FLAGS.max_frames], True


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not (flags.FLAGS.is_parsed() and flags.FLAGS["verbosity"].present):
    logging.set_verbosity(logging.ERROR)          # Orbax logs every restore
  pairs, folder = pairs_from_flags()
  # A bad checkpoint, camera, calibration file or image pair raises an errors.UserInputError
  # before any work starts; cli.run prints it as one message and exits 2.
  rep = runner.run(FLAGS.checkpoint, pairs, FLAGS.out, camera=FLAGS.camera,
                        calib=FLAGS.calib, camera_height=FLAGS.camera_height,
                        pitch_deg=FLAGS.pitch, ipm=FLAGS.ipm, resize=FLAGS.resize,
                        step=FLAGS.step, gif=folder, gif_fps=FLAGS.gif_fps,
                        save_probs=FLAGS.save_probs)
  if rep["frames"] > 1:
    print(f"{rep['frames']} frames in {rep['seconds']:.2f} s: {rep['frames_per_s']:.2f} frames/s "
          f"after the first frame ({rep['first_frame_s']:.2f} s, compilation included); "
          f"IPM {rep['ipm']}")
  else:
    print(f"1 frame in {rep['seconds']:.2f} s (compilation included); IPM {rep['ipm']}")
  print(f"wrote {FLAGS.out}: {', '.join(rep['outputs'][-1].values())}"
        + (f", {rep['gif']}" if rep["gif"] else ""))
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
