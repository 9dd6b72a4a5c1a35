"""Trivial baselines that need no training: floors for the eval tables."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import imageio
from eval import scene as scene_lib


def nearest_view(scene_dir, out_dir, *, image_set: str | None = None) -> Path:
  """Predicts each test view by the training image whose camera is closest in angle.

  Writes `<out_dir>/<test frame name>.png` (sRGB), the layout eval.cli reads.
  """
  scene = scene_lib.load_scene(scene_dir, require_test=True)
  train = scene_lib.load_split(scene, "train", image_set=image_set, color_space="srgb")
  test_frames = scene.frames_in("test")
  centre = np.asarray(scene.bounds.center if scene.bounds.type == "sphere" else np.mean(scene.bounds.box(), 0))
  def unit_dirs(c2ws):
    d = np.asarray(c2ws)[:, :3, 3] - centre
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
  train_dirs = unit_dirs(train.camera_to_world)
  test_dirs = unit_dirs([f.camera_to_world for f in test_frames])
  nearest = np.argmax(test_dirs @ train_dirs.T, axis=1)
  out_dir = Path(out_dir)
  for frame, k in zip(test_frames, nearest):
    image = train.images[k]
    if image.shape[:2] != (frame.intrinsics.height, frame.intrinsics.width):
      raise ValueError(f"{scene_dir}: nearest-view baseline needs equal train/test image sizes")
    imageio.write_png(out_dir / f"{frame.name}.png", image)
  return out_dir
