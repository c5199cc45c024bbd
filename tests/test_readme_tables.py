"""tools/readme_tables.py: the README's result tables are the committed study tables."""
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools"))

import readme_tables  # noqa: E402

SECTIONS = readme_tables.FILES["README.md"]


@pytest.mark.parametrize("path", list(readme_tables.FILES))
def test_the_result_tables_equal_the_committed_results(path):
  text = open(os.path.join(ROOT, path)).read()
  new, changed = readme_tables.rewrite(text, os.path.join(ROOT, "results", "synthetic"),
                                       readme_tables.FILES[path], path)
  assert changed == [], f"run python tools/readme_tables.py: {path} {changed} differ"
  assert new == text


def _results(tmp_path):
  tables = {
      "ablation": ["| row | seeds | mIoU | " + " | ".join(f"c{i}" for i in range(3, 14)) + " |",
                   "|" + "---|" * 14,
                   "| full | 3 | 49.44 ± 5.01 | " + " | ".join(str(i) for i in range(3, 14)) + " |",
                   "| cmd | 0 | – | " + " | ".join("–" for _ in range(3, 14)) + " |",
                   "", "5 runs, 0.9 h of training and evaluation in all (9.0 min median per run)."],
  }
  for study in ("parallax", "probe", "data_amount", "geometry"):
    tables[study] = ["| row | seeds | x |", "|---|---|---|", f"| {study} | 1 | 7 |"]
  for study, lines in tables.items():
    os.makedirs(tmp_path / study)
    (tmp_path / study / "table.md").write_text("\n".join(lines) + "\n")
  return tmp_path


README = """# t
### The paper's ablation (`--study=ablation`)

text before

| old | table |
|---|---|
| full | 1 |

3 runs, 0.5 h of training and evaluation in all (8.0 min median per run).

text after
### Does the stereo branch use parallax? (`--study=parallax`)
| old |
### The disparity probe (`--study=probe`)
| old |
### Data amount (`--study=data_amount`)
| old |
## Beyond the paper: exact geometry
| old |
## Next
| untouched | table |
"""


def test_rewrite_selects_columns_drops_unreached_rows_and_replaces_the_wall_line(tmp_path):
  new, changed = readme_tables.rewrite(README, str(_results(tmp_path)), SECTIONS)
  assert len(changed) == 5
  lines = new.split("\n")
  i = lines.index("text before")
  assert lines[i + 2] == "| row | seeds | mIoU | " + " | ".join(
      f"c{k}" for k in range(3, 12)) + " |"                  # columns 0-11 of 14
  assert lines[i + 3] == "|" + "---|" * 12
  assert lines[i + 4].startswith("| full | 3 | 49.44 ± 5.01 | 3 | ") and lines[i + 4].endswith(
      "| 11 |")
  assert not any(ln.startswith("| cmd") for ln in lines)           # no seed reached it
  assert lines[i + 5] == "" and lines[i + 6].startswith("5 runs, 0.9 h")
  assert lines[i + 7:i + 9] == ["", "text after"]
  assert "3 runs, 0.5 h" not in new
  assert "| geometry | 1 | 7 |" in new and "| untouched | table |" in new
  again, changed = readme_tables.rewrite(new, str(tmp_path), SECTIONS)
  assert changed == [] and again == new


def test_a_missing_section_or_table_is_named(tmp_path):
  res = str(_results(tmp_path))
  with pytest.raises(SystemExit, match="no section starting '### Data amount'"):
    readme_tables.rewrite(README.replace("### Data amount", "### Amounts"), res, SECTIONS)
  with pytest.raises(SystemExit, match="exact geometry' of README.md has no table"):
    readme_tables.rewrite(README.replace("## Beyond the paper: exact geometry\n| old |",
                                         "## Beyond the paper: exact geometry\nno table"), res,
                          SECTIONS)
  os.remove(tmp_path / "probe" / "table.md")
  with pytest.raises(SystemExit, match="probe/table.md does not exist"):
    readme_tables.rewrite(README, res, SECTIONS)
