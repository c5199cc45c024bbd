"""CLI: python -m sbevnet_jax.data.synthetic --out DIR [--num-train N --num-test M ...]."""
import argparse
import json
import sys
import time

from sbevnet_jax.data.synthetic import writer


def _size(text):
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 192x112, got {text!r}") from None
  return w, h


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m sbevnet_jax.data.synthetic", description=__doc__)
  p.add_argument("--out", required=True, help="output folder (dataset.json goes there)")
  p.add_argument("--num-train", type=int, default=600)
  p.add_argument("--num-test", type=int, default=100)
  p.add_argument("--size", type=_size, default=None,
                 help="image WxH (default 192x112; the CARLA camera is scaled to it)")
  p.add_argument("--n-hmap", type=int, default=None, help="BEV cells per side (default 48)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--jitter-camera", action="store_true", help="per-sample cameras")
  p.add_argument("--supersample", type=int, default=2)
  p.add_argument("--noise-std", type=float, default=1.0)
  p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
  p.add_argument("--carla", action="store_true",
                 help="CARLA's full geometry (512x288, n_hmap 100) unless --size/--n-hmap say otherwise")
  p.add_argument("--overwrite", action="store_true")
  p.add_argument("--no-progress", action="store_true")
  a = p.parse_args(argv)
  w, h = a.size if a.size else (None, None)
  t0 = time.time()
  path = writer.generate(a.out, num_train=a.num_train, num_test=a.num_test, image_w=w, image_h=h,
                         n_hmap=a.n_hmap, seed=a.seed, jitter_camera=a.jitter_camera,
                         supersample=a.supersample, noise_std=a.noise_std,
                         geometry=writer.CARLA_GEOMETRY if a.carla else None,
                         workers=a.workers, progress=not a.no_progress, overwrite=a.overwrite)
  print(json.dumps({"dataset_json": path, "seconds": round(time.time() - t0, 1),
                    "num_train": a.num_train, "num_test": a.num_test}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
