"""Reproduces the paper's comparisons as resumable studies: trains and evaluates every row per seed.

  python reproduce.py --config=configs/synthetic.py --study=ablation [--seeds=0,1,2]
                      [--variants=stereo,full] [--out=DIR] [--runs_root=DIR] [--dry_run]
                      [--max_runs=N] [--config.optim.num_epochs=6 ...]
  python reproduce.py --study=ablation --verify=full:0 [--scratch=DIR]   # retrain one record
  python reproduce.py --report      # every study's tables from its results; docs/results.md

Studies: ablation, self_supervised, probe, parallax, data_amount, geometry (see
sbevnet_jax/studies/ and docs/studies.md). Run it again to continue: finished runs are
skipped, an interrupted one resumes from its last checkpoint. Outputs: results.json, table.md,
claims.md and pictures in --out (default results/<config.name>/<study>/), every table headed
by the training condition of its rows.
"""
from sbevnet_jax import host_malloc

if __name__ == "__main__":           # run, not imported (tests import the module)
  host_malloc.reexec_with_tcmalloc()   # before jax is imported: see host_malloc

import os
import tempfile

from absl import app, flags

from sbevnet_jax import cli, fileio, sharding, studies
from sbevnet_jax.studies import runner
from sbevnet_jax.studies import verify as verify_study

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
_CONFIG = cli.DEFINE_config("config", "configs/synthetic.py", "base config file; every row's "
                            "overrides apply on top of it, and so do --config.X=... flags",
                            flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json every row reads unless it renders its own (default: the "
                        "config's data.dataset_json)", FLAGS, config="config")
flags.DEFINE_string("study", None, f"which study: {', '.join(sorted(studies.STUDIES))} (or "
                    "--report)", **_F)
flags.DEFINE_boolean("report", False, "rewrite every study's tables and pictures from its "
                     "recorded results (nothing is trained) and write docs/results.md", **_F)
flags.DEFINE_list("seeds", [], "seeds of every row (default: the study's, 0,1,2; the parallax "
                  "study's levers 0)", **_F)
flags.DEFINE_list("variants", [], "only these rows of the study (names as in its table; "
                  "default: all)", **_F)
flags.DEFINE_string("out", None, "output folder (default: results/<config.name>/<study>)", **_F)
flags.DEFINE_string("runs_root", None, "where run directories go (default: "
                    "runs/<config.name>/studies)", **_F)
flags.DEFINE_boolean("dry_run", False, "list what is done and what remains, with a time "
                     "estimate, and exit", **_F)
flags.DEFINE_integer("max_runs", None, "stop after this many new training runs (default: no "
                     "limit)", **_F)
flags.DEFINE_integer("steps", 600, "training steps of each disparity probe (the committed "
                     "probe rows used 600)", **_F)
flags.DEFINE_string("verify", None, "ROW:SEED: retrain this recorded seed into --scratch and "
                    "report whether its record is bitwise the same (else the fields and the "
                    "provenance that differ); exit 1 when it differs", **_F)
flags.DEFINE_string("scratch", None, "--verify's folder for the retrained run (default: a new "
                    "temporary folder)", **_F)
REPORT_ORDER = ("ablation", "self_supervised", "probe", "parallax", "data_amount", "geometry")
RESULTS_PAGE = "docs/results.md"


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if FLAGS.report:
    return write_report()
  if not FLAGS.study:
    raise app.UsageError("--study is required (or --report)")
  sharding.maybe_initialize_distributed()
  seeds = [int(s) for s in FLAGS.seeds] or None
  plan = studies.make_plan(_CONFIG.value, FLAGS.study, seeds=seeds,
                           variants=FLAGS.variants, runs_root=FLAGS.runs_root, out_dir=FLAGS.out)
  if FLAGS.verify:
    return verify(plan)
  if FLAGS.dry_run:
    print(studies.describe(plan, studies.load_results(plan.out_dir)))
    return
  studies.execute(plan, max_runs=FLAGS.max_runs, probe_steps=FLAGS.steps)
  with open(f"{plan.out_dir}/table.md") as f:
    print(f.read())
  print(studies.describe(plan, studies.load_results(plan.out_dir)))


def verify(plan) -> int:
  """--verify=ROW:SEED (`runner.verify`): 0 when the retrained record is bitwise the same."""
  row, sep, seed = FLAGS.verify.rpartition(":")
  if not sep or not row or not seed.isdigit():
    raise app.UsageError(f"--verify={FLAGS.verify!r}: expected ROW:SEED, e.g. full:0")
  scratch = FLAGS.scratch or tempfile.mkdtemp(prefix="sbevnet_verify_")
  out = verify_study.verify(plan, row, int(seed), scratch)
  print(verify_study.verify_text(row, int(seed), out))
  return 0 if out["same"] else 1


def write_report() -> None:
  """Every study's outputs from its committed results, then the results page."""
  pages = []
  for study in REPORT_ORDER:
    plan = studies.make_plan(_CONFIG.value, study, seeds=[int(s) for s in FLAGS.seeds] or None,
                             runs_root=FLAGS.runs_root)
    if not os.path.exists(os.path.join(plan.out_dir, studies.RESULTS_FILE)):
      print(f"{study}: no results in {plan.out_dir}; left out")
      continue
    pages.append((study, runner.rewrite_outputs(plan, log=print), plan.out_dir))
    print(f"{study}: {plan.out_dir}/table.md")
  fileio.atomic_write(RESULTS_PAGE, studies.results_page(pages, os.path.dirname(RESULTS_PAGE)))
  print(f"wrote {RESULTS_PAGE}")


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
