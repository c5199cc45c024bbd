"""Copies the committed study tables into the README and docs, so their result tables are the runner's.

  python tools/readme_tables.py            # rewrite the result tables in place
  python tools/readme_tables.py --check    # exit 1 (naming the sections) if any differs

Each section below (a file and a heading) holds one markdown table that is a column
selection of `results/synthetic/<study>/table.md` (rows of a study that no seed has reached
are left out), followed by the study's wall-time line. Nothing else in the files is touched.
"""
from __future__ import annotations

import argparse
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# file (from the repository root) -> its sections: (heading prefix, study, the table.md
# columns it shows, None = all)
FILES = {
    "README.md": (
        ("### The paper's ablation", "ablation", tuple(range(12))),
        ("### Does the stereo branch use parallax?", "parallax", tuple(range(9))),
        ("### The disparity probe", "probe", None),
        ("### Data amount", "data_amount", tuple(range(9)) + (10,)),
        ("## Beyond the paper: exact geometry", "geometry", tuple(range(9)))),
    "docs/geometry.md": (
        ("## What the correction is worth", "geometry", (0, 1, 2, 5, 8)),),
}
WALL = re.compile(r"^(\d+ runs, |Probe wall times: )")


def _cells(line: str) -> list[str]:
  return [c.strip() for c in line.strip().strip("|").split("|")]


def study_block(results_dir: str, study: str, columns) -> list[str]:
  """The README's lines for one study: the selected table, a blank line, the wall line."""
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
    keep = cells if columns is None else [cells[c] for c in columns if c < len(cells)]
    out.append("|" + "---|" * len(keep) if i == 1 else "| " + " | ".join(keep) + " |")
  return out + ([""] + wall[:1] if wall else [])


def rewrite(text: str, results_dir: str, sections, name: str = "README.md"
            ) -> tuple[str, list[str]]:
  """`text` (the file `name`) with every section's table block replaced; the headings of the
  sections changed."""
  lines = text.split("\n")
  changed = []
  for heading, study, columns in sections:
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
    if j < end and WALL.match(lines[j]):
      last = j
    new = study_block(results_dir, study, columns)
    if lines[first:last + 1] != new:
      changed.append(heading)
      lines[first:last + 1] = new
  return "\n".join(lines), changed


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--check", action="store_true", help="report differences, change nothing")
  ap.add_argument("--results", default=os.path.join(ROOT, "results", "synthetic"),
                  help="the folder of the studies' results")
  args = ap.parse_args(argv)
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
