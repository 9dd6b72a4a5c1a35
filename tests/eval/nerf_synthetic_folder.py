"""A small NeRF-synthetic folder (transforms_{train,test}.json + RGBA PNGs) for importer tests."""
import json

import numpy as np

from eval import cameras, imageio


def write_nerf_synthetic(root, n=3, w=20, h=16, angle=0.8, *, images=None, illumination=None):
  """n views a split looking at the origin from random positions.

  images: [n, h, w, 4] RGBA in [0, 1], the same for both splits (default: random pixels).
  illumination: n values for the training frames' "illumination" key (default: no key).
  """
  rng = np.random.default_rng(0)
  for split in ("train", "test"):
    (root / split).mkdir(parents=True)
    frames = []
    for k in range(n):
      c2w = cameras.look_at(rng.normal(size=3) * 2 + [0, 0, 3], [0, 0, 0])
      rgba = rng.random((h, w, 4)) if images is None else images[k]
      imageio.write_png(root / split / f"r_{k}.png", rgba)
      frames.append({"file_path": f"./{split}/r_{k}", "rotation": 0.0, "transform_matrix": c2w.tolist()})
      if illumination is not None and split == "train":
        frames[-1]["illumination"] = illumination[k]
    (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
