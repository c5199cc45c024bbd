"""tools/readme_tables.py: the README's headline table is the committed study table."""
import glob
import os
import re
import sys

import pytest
from helpers import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))

import readme_tables


@pytest.mark.parametrize("path", list(readme_tables.FILES))
def test_the_result_tables_equal_the_committed_results(path):
  text = open(os.path.join(ROOT, path)).read()
  new, changed = readme_tables.rewrite(text, os.path.join(ROOT, "results", "synthetic"),
                                       readme_tables.FILES[path], path)
  assert changed == [], f"run python tools/readme_tables.py: {path} {changed} differ"
  assert new == text


def _results(tmp_path):
  lines = ["**Training condition.** ...", "",
           "| row | seeds | mIoU | " + " | ".join(f"c{i}" for i in range(3, 14)) + " |",
           "|" + "---|" * 14,
           "| full | 3 | 49.44 ± 5.01 | " + " | ".join(str(i) for i in range(3, 14)) + " |",
           "| full ensemble | 3 | 53.29 | " + " | ".join("e" for _ in range(3, 14)) + " |",
           "| cmd | 0 | – | " + " | ".join("–" for _ in range(3, 14)) + " |",
           "| stereo ensemble | 3 | 41.36 | " + " | ".join("e" for _ in range(3, 14)) + " |",
           "", "5 runs, 0.9 h of training and evaluation in all (9.0 min median per run)."]
  os.makedirs(tmp_path / "ablation")
  (tmp_path / "ablation" / "table.md").write_text("\n".join(lines) + "\n")
  return tmp_path


README = """# t
## Results

text before

| old | table |
|---|---|
| full | 1 |

text after
## Next
| untouched | table |
"""
SECTIONS = (("## Results", "ablation", (0, 1, 2, 5), readme_tables.HEADLINE_ROWS, False),)


def test_rewrite_selects_columns_and_rows_and_drops_unreached_rows(tmp_path):
  new, changed = readme_tables.rewrite(README, str(_results(tmp_path)), SECTIONS)
  assert changed == ["## Results"]
  lines = new.split("\n")
  i = lines.index("text before")
  assert lines[i + 2:i + 6] == ["| row | seeds | mIoU | c5 |", "|---|---|---|---|",
                                "| full | 3 | 49.44 ± 5.01 | 5 |",
                                "| full ensemble | 3 | 53.29 | e |"]
  assert lines[i + 6:i + 8] == ["", "text after"]          # no wall line; no other ensemble
  assert "| cmd" not in new and "| untouched | table |" in new
  again, changed = readme_tables.rewrite(new, str(tmp_path), SECTIONS)
  assert changed == [] and again == new
  with_wall = (SECTIONS[0][:4] + (True,),)
  new, _ = readme_tables.rewrite(README, str(tmp_path), with_wall)
  assert "5 runs, 0.9 h" in new


def test_a_missing_section_or_table_is_named(tmp_path):
  res = str(_results(tmp_path))
  with pytest.raises(SystemExit, match="no section starting '## Results'"):
    readme_tables.rewrite(README.replace("## Results", "## Outcomes"), res, SECTIONS)
  with pytest.raises(SystemExit, match="Results' of README.md has no table"):
    readme_tables.rewrite("## Results\nno table\n", res, SECTIONS)
  os.remove(tmp_path / "ablation" / "table.md")
  with pytest.raises(SystemExit, match="ablation/table.md does not exist"):
    readme_tables.rewrite(README, res, SECTIONS)


def test_the_first_commands_figure_is_the_ablations_full_seed_0_on_the_cpu_it_names():
  import json
  import re
  readme = open(os.path.join(ROOT, "README.md")).read()
  m = re.search(r"leaves the run in `runs/synthetic/ckpt_0`:\s+([\d.]+) mIoU on the (\S+) EPYC",
                readme)
  assert m, "the README's first-command figure"
  with open(os.path.join(ROOT, "results", "synthetic", "ablation", "results.json")) as f:
    rows = {r["name"]: r for r in json.load(f)["rows"]}
  rec = rows["full"]["seeds"]["0"]
  assert m.group(1) == f"{100 * rec['miou']:.2f}"
  assert rec["provenance"]["cpu"].endswith(m.group(2)) and not rec["provenance"]["dirty"]
  shipped = open(os.path.join(ROOT, "docs", "shipped_model.md")).read()
  assert f"**{100 * rec['miou']:.2f} mIoU**" in shipped          # the shipped model is that run


def test_ci_runs_exactly_the_readmes_two_commands_test_one():
  import re
  readme = open(os.path.join(ROOT, "README.md")).read()
  blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
  install, tests = blocks[0].strip(), blocks[1].strip()
  assert install.endswith("pip install -e . && python train.py --config=configs/synthetic.py")
  assert "ruff check ." in tests and '-m "not slow"' in tests and "-m slow" in tests
  ci = [line for line in open(os.path.join(ROOT, ".ci", "run")).read().splitlines()
        if line and not line.startswith(("#", "set ", "cd "))]
  assert ci == [tests]


def test_every_spread_in_the_readmes_results_is_in_a_committed_table_or_claims_file():
  """A figure "mean ± spread" in the README's results is copied from the committed study
  outputs (`results/synthetic/*/table.md`, `claims.md`), so it changes when they do."""
  text = open(os.path.join(ROOT, "README.md")).read()
  section = text[text.index("## Results"):text.index("\n## ", text.index("## Results") + 3)]
  figures = re.findall(r"[+-]?\d+\.\d+ ± \d+\.\d+", section)
  outputs = "".join(open(f).read() for f in glob.glob(
      os.path.join(ROOT, "results", "synthetic", "*", "*.md")))
  assert len(figures) > 20
  assert [f for f in figures if f.lstrip("+") not in outputs] == []
