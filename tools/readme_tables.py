"""Copies the committed study tables into the README and docs, so their result tables are the
runner's.

  python tools/readme_tables.py            # rewrite the result tables in place
  python tools/readme_tables.py --check    # exit 1 (naming the sections) if any differs

Each section below (a file and a heading) holds one markdown table that is a selection of the
columns and rows of `results/synthetic/<study>/table.md` (rows of a study that no seed has
reached are left out), optionally followed by the study's wall-time line. Nothing else in the
files is touched.
"""
from __future__ import annotations

import argparse
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# file (from the repository root) -> its sections: (heading prefix, study, the table.md columns
# it shows (None = all), the rows it shows (None = all), whether the wall-time line follows)
HEADLINE_ROWS = lambda name: "ensemble" not in name or name == "full ensemble"
FILES = {
    "README.md": (
        ("## Results", "ablation", (0, 1, 2, 3, 4, 5, 6, 7, 8, 10), HEADLINE_ROWS, False),),
    "docs/geometry.md": (
        ("## What the correction is worth", "geometry", (0, 1, 2, 5, 8, 14), None, True),),
}
WALL = re.compile(r"^(\d+ runs, |Probe wall times: )")


def _cells(line: str) -> list[str]:
  return [c.strip() for c in line.strip().strip("|").split("|")]


def study_block(results_dir: str, study: str, columns, rows=None, wall_line: bool = True
                ) -> list[str]:
  """A file's lines for one study: the selected columns of the rows `rows` keeps (by name) of
  its table, then (`wall_line`) a blank line and the wall-time line."""
  path = os.path.join(results_dir, study, "table.md")
  if not os.path.exists(path):
    raise SystemExit(f"readme_tables: {path} does not exist (run reproduce.py --study={study})")
  lines = open(path).read().splitlines()
  table = [ln for ln in lines if ln.startswith("|")]
  wall = [ln for ln in lines if WALL.match(ln)]
  out = []
  for i, ln in enumerate(table):
    cells = _cells(ln)
    if i >= 2 and len(cells) > 1 and cells[1] == "0":        # a row no seed has reached
      continue
    if i >= 2 and rows is not None and not rows(cells[0]):
      continue
    keep = cells if columns is None else [cells[c] for c in columns if c < len(cells)]
    out.append("|" + "---|" * len(keep) if i == 1 else "| " + " | ".join(keep) + " |")
  return out + ([""] + wall[:1] if wall and wall_line else [])


def rewrite(text: str, results_dir: str, sections, name: str = "README.md"
            ) -> tuple[str, list[str]]:
  """`text` (the file `name`) with every section's table block replaced; the headings of the
  sections changed."""
  lines = text.split("\n")
  changed = []
  for heading, study, columns, rows, wall_line in sections:
    start = next((i for i, ln in enumerate(lines) if ln.startswith(heading)), None)
    if start is None:
      raise SystemExit(f"readme_tables: {name} has no section starting {heading!r}")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("#")
                and not lines[i].startswith("#!")), len(lines))
    first = next((i for i in range(start, end) if lines[i].startswith("|")), None)
    if first is None:
      raise SystemExit(f"readme_tables: section {heading!r} of {name} has no table")
    last = first
    while last + 1 < end and lines[last + 1].startswith("|"):
      last += 1
    j = last + 1                           # the wall line, if one follows after a blank line
    while j < end and not lines[j].strip():
      j += 1
    if j < end and WALL.match(lines[j]) and wall_line:
      last = j
    new = study_block(results_dir, study, columns, rows, wall_line)
    if lines[first:last + 1] != new:
      changed.append(heading)
      lines[first:last + 1] = new
  return "\n".join(lines), changed


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--check", action="store_true", help="report differences, change nothing")
  ap.add_argument("--results", default=os.path.join(ROOT, "results", "synthetic"),
                  help="the folder of the studies' results")
  return ap


def main(argv=None) -> int:
  args = parser().parse_args(argv)
  differ = 0
  for name, sections in FILES.items():
    path = os.path.join(ROOT, name)
    text = open(path).read()
    new, changed = rewrite(text, args.results, sections, name)
    differ += len(changed)
    if args.check:
      for h in changed:
        print(f"{name}: the table under {h!r} differs from the committed results")
      continue
    if changed:
      open(path, "w").write(new)
    print(f"{name}: {len(changed)} table(s) rewritten"
          + (f" ({', '.join(changed)})" if changed else ""))
  return 1 if args.check and differ else 0


if __name__ == "__main__":
  sys.exit(main())
