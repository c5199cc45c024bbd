"""The paper's comparisons as resumable studies (`reproduce.py`): one module per job.

  rows      the studies' rows (`STUDIES`), the levers of the parallax study, the paper's numbers
  identity  run identity: a row's config -> its hash and run directory (runs are shared)
  runner    the plan, training / evaluating / probing what is not done, seed ensembles, the
            dry run (`describe`)
  stats     seed statistics and the comparison of two rows (difference, SE, verdict)
  report    the tables, the claims, the training condition, and the files they go to
  plots     the studies' pictures
  page      the results page (docs/results.md)
docs/studies.md describes the studies and how to run them.
"""
from sbevnet_jax.config_lib import apply_overrides, with_seed
from sbevnet_jax.studies.condition import training_condition
from sbevnet_jax.studies.identity import config_hash, run_dir
from sbevnet_jax.studies.page import results_page
from sbevnet_jax.studies.plots import PLOTS
from sbevnet_jax.studies.report import (
                                        RESULTS_FILE,
                                        claims,
                                        claims_table,
                                        markdown_table,
                                        write_outputs,
)
from sbevnet_jax.studies.rows import (
                                        ABLATION_VARIANTS,
                                        DEFAULT_LEVERS,
                                        DEPTH_SIGNALS,
                                        PAPER,
                                        PAPER_SETUP,
                                        STUDIES,
                                        Row,
                                        levers,
)
from sbevnet_jax.studies.runner import (
                                        Plan,
                                        Task,
                                        describe,
                                        execute,
                                        finalize,
                                        load_results,
                                        make_plan,
                                        status,
                                        tasks,
)
from sbevnet_jax.studies.stats import compare, summarise

__all__ = ["ABLATION_VARIANTS", "DEFAULT_LEVERS", "DEPTH_SIGNALS", "PAPER", "PAPER_SETUP", "PLOTS",
           "RESULTS_FILE", "STUDIES", "Plan", "Row", "Task", "apply_overrides", "claims",
           "claims_table", "compare", "config_hash", "describe", "execute", "finalize", "levers",
           "load_results", "make_plan", "markdown_table", "results_page", "run_dir", "status",
           "summarise", "tasks", "training_condition", "with_seed",
           "write_outputs"]
