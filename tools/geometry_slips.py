"""Where the reference's sampling tables really sample: the slips of its stereo-BEV and
feature-IPM tables (`model.exact_geometry` = False), in BEV cells and pixels per depth bin.

  python tools/geometry_slips.py [--config=configs/carla.py] [--feature_centre=0.5]

Prints one row per branch and depth bin: max |dX|, max |dY| (cells), median dX, max |du| and
max |dd| (stereo) or |dv| (IPM) in px; docs/geometry.md quotes them. `reference_slips` and
`slip_summary` are the functions behind it (tests/test_exact_geometry.py checks them).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sbevnet_jax import config_lib, geometry


def reference_slips(cam: geometry.Camera, grid: geometry.BEVGrid, image_w: int, image_h: int,
                    max_disp: int, height: float = 1.5, feature_centre: float = 0.5) -> dict:
  """Where the reference tables (exact=False) really sample, as BEV-cell offsets.

  For each cell (Y, X) the reference table reads some position of its source; this maps that
  position back to the scene point whose features sit there (the conventions of
  `feature_index` and `exact_stereo_positions`) and returns that point's cell coordinates
  minus (Y, X). `feature_centre` is the continuous image coordinate of feature 0's centre
  (0.5: the backbone's sample, ours; 2.0: the centre of the 4x4 block, the parity README's
  reading).

  Returns {'stereo': {...}, 'ipm_feat': {...}}, each with float64 [n, n] arrays `dX` (depth,
  cells; + = farther), `dY` (lateral, cells), `du` (image column, px) and `dd` (stereo:
  disparity, px) or `dv` (IPM: image row, px), NaN where the branch does not see the cell
  (stereo: column outside the image, disparity above max_disp or below 0.5 px, where the
  reference reads before the zero-disparity sample; IPM: ground point outside the image).
  """
  s = geometry.FEATURE_STRIDE
  x, y = geometry.bev_cell_points(grid)
  u, v, d = geometry.project_points(cam, grid, x, y, 0.0, height)
  yy, xx = np.meshgrid(np.arange(grid.n), np.arange(grid.n), indexing="ij")
  seen = (u >= 0) & (u < image_w) & (v >= 0) & (v < image_h) & (d <= max_disp)

  # stereo: reference index positions in the [W, max_disp] map (float32, as its grid)
  g = geometry.stereo_grid(cam, grid, image_w, max_disp)
  disp_pos = geometry._grid_sample_pos(g[..., 0], max_disp).astype(np.float64)
  col_pos = geometry._grid_sample_pos(g[..., 1], image_w).astype(np.float64)
  w4, levels = image_w // s, max_disp // s
  u_true = s * col_pos * (w4 - 1) / (image_w - 1) + feature_centre
  d_true = s * disp_pos * (levels - 1) / (max_disp - 1)
  ok = (u >= 0) & (u < image_w) & (d <= max_disp) & (disp_pos > 0)   # any height: no v test
  with np.errstate(divide="ignore", invalid="ignore"):
    z_true = np.where(ok, geometry.disparity_to_depth(d_true, cam.f, cam.tx), np.nan)
    y_true = grid.ext_y + (u_true - cam.cx) * z_true / cam.f
  nan = lambda a: np.where(ok, a, np.nan)
  stereo = {"dX": nan((z_true + grid.ext_x - grid.xmin) / grid.dx - xx),
            "dY": nan((y_true - grid.ymin) / grid.dy - yy),
            "du": nan(u_true - u), "dd": nan(d_true - d)}

  # feature IPM: reference index positions in the [H/4, W/4] feature map
  m = geometry.ground_homography(cam, grid, height)
  h4 = image_h // s
  pos_c = (u / s) * w4 / (w4 - 1) - 0.5
  pos_r = (v / s) * h4 / (h4 - 1) - 0.5
  pu, pv = s * pos_c + feature_centre, s * pos_r + feature_centre
  q = np.einsum("ij,...j->...i", m, np.stack([pu, pv, np.ones_like(pu)], -1))
  qx, qy = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]       # warp pixel (q, r) = (n-1-Y, X)
  nan = lambda a: np.where(seen, a, np.nan)
  ipm = {"dX": nan(qy - xx), "dY": nan((grid.n - 1 - qx) - yy), "du": nan(pu - u),
         "dv": nan(pv - v)}
  return {"stereo": stereo, "ipm_feat": ipm}


def slip_summary(slips: dict, grid: geometry.BEVGrid, edges=(5.0, 10.0, 20.0, 30.0)) -> list:
  """Per depth bin (x, m) and branch of `reference_slips`: (branch, 'a-b m', max |dX|,
  max |dY|, median dX (cells), max |du|, max |dd| or |dv| (px))."""
  x, _ = geometry.bev_cell_points(grid)
  bounds = [grid.xmin, *[e for e in edges if grid.xmin < e < grid.xmax], grid.xmax]
  rows = []
  for branch, sl in slips.items():
    other = sl["dd"] if "dd" in sl else sl["dv"]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
      sel = (x >= lo) & (x < hi) & np.isfinite(sl["dX"])
      if not sel.any():
        continue
      rows.append((branch, f"{lo:g}-{hi:g} m", float(np.abs(sl["dX"][sel]).max()),
                   float(np.abs(sl["dY"][sel]).max()), float(np.median(sl["dX"][sel])),
                   float(np.abs(sl["du"][sel]).max()), float(np.abs(other[sel]).max())))
  return rows


def parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--config", default="configs/carla.py", help="the config whose rig is read")
  p.add_argument("--feature_centre", type=float, default=0.5,
                 help="continuous image coordinate of feature 0's centre (0.5: ours; 2.0: the "
                      "centre of the 4x4 block)")
  return p


def main(argv=None) -> int:
  a = parser().parse_args(argv)
  g = config_lib.load_config(a.config).geometry
  grid = geometry.BEVGrid.from_config(g)
  s = reference_slips(geometry.Camera.from_config(g), grid, int(g.image_w), int(g.image_h),
                      int(g.max_disp), float(g.camera_height), a.feature_centre)
  print("| branch | depth | max abs dX (cells) | max abs dY (cells) | median dX | "
        "max abs du (px) | max abs dd / dv (px) |")
  print("|---|---|---|---|---|---|---|")
  for row in slip_summary(s, grid):
    print("| " + " | ".join([row[0], row[1]] + [f"{v:.2f}" for v in row[2:]]) + " |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
