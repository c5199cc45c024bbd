"""Charts (matplotlib): mIoU within and beyond a distance from the camera, one line per model
(`plot_distance_curves`, the evaluator's picture; `distance_axes`, which the studies' charts
in `sbevnet_jax.studies.plots` draw on too). The other pictures are PIL images: `viz`.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure


def distance_axes(fig, series) -> None:
  """Two panels, mIoU within d and beyond d: one line per (label, d, within, beyond, band,
  emphasis) in `series`; `band` (or None) holds the (within, beyond) spreads drawn around the
  line; emphasis draws a thick solid line (an ensemble)."""
  axes = fig.subplots(1, 2, sharey=True)
  for k, (ax, title) in enumerate(((axes[0], "cells at most d from the camera"),
                                   (axes[1], "cells more than d from the camera"))):
    for label, d, within, beyond, band, emphasis in series:
      y = np.array([np.nan if v is None else 100 * v for v in (within, beyond)[k]])
      line = ax.plot(d, y, marker="o", lw=2.5 if emphasis else 1.2,
                     ls="-" if emphasis else "--", label=label)[0]
      if band is not None:
        ax.fill_between(d, y - 100 * np.asarray(band[k]), y + 100 * np.asarray(band[k]),
                        alpha=0.2, color=line.get_color())
    ax.set_xlabel("d (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
  axes[0].set_ylabel("mIoU (%)")
  axes[1].legend(fontsize=8)


def plot_distance_curves(curves: Mapping[str, Mapping], path, *, title: str = "") -> None:
  """Writes a PNG: mIoU over cells within d (left) and beyond d (right), one line per model.

  Args:
    curves: model name -> `metrics.distance_curves(...)` output ({'d', 'within', 'beyond'}).
  """
  fig = Figure(figsize=(10, 4))
  distance_axes(fig, [(name, c["d"], c["within"]["miou"], c["beyond"]["miou"], None,
                        name.startswith("ensemble")) for name, c in curves.items()])
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(str(path), dpi=100)
