"""The trivial relighting baselines a relighting model must beat.

* identity: the input images unchanged (no relighting at all).
* colour transfer: each view's foreground pixels get the per-channel mean and
  standard deviation of the reference view's foreground (Reinhard-style, in the
  images' own sRGB space); the background is left as it is.
"""
import numpy as np


def color_transfer(images: np.ndarray, masks: np.ndarray, reference: int) -> np.ndarray:
  """images [N, H, W, 3] in [0, 1], masks [N, H, W] (coverage in [0, 1]) -> [N, H, W, 3] in [0, 1].

  The reference view comes back unchanged. A view with an empty foreground is
  left unchanged (nothing to match).
  """
  images = np.asarray(images, np.float64)
  fg = np.asarray(masks, np.float64) > 0.5

  def stats(k):
    px = images[k][fg[k]]
    return px.mean(0), px.std(0)

  if not fg[reference].any():
    return images.copy()
  ref_mean, ref_std = stats(reference)
  out = images.copy()
  for k in range(len(images)):
    if k == reference or not fg[k].any():
      continue
    mean, std = stats(k)
    out[k][fg[k]] = (images[k][fg[k]] - mean) / np.maximum(std, 1e-6) * ref_std + ref_mean
  return np.clip(out, 0.0, 1.0)


# Oracles: they read the ground truth, so they are no baselines a model must beat; they say
# how much of the colour-transfer baseline's error is global colour and how much is shading
# that varies over the image (what a relighting model has to get right on its own).


def oracle_affine(images: np.ndarray, targets: np.ndarray, masks: np.ndarray) -> np.ndarray:
  """Per view and channel, the least-squares affine map of the foreground pixels onto the
  targets' (images, targets [N, H, W, 3] in [0, 1], masks [N, H, W]) -> [N, H, W, 3] in [0, 1]:
  the best any global colour transfer can do."""
  images, targets = np.asarray(images, np.float64), np.asarray(targets, np.float64)
  fg = np.asarray(masks, np.float64) > 0.5
  out = images.copy()
  for k in range(len(images)):
    if fg[k].sum() < 2:
      continue
    x, y = images[k][fg[k]], targets[k][fg[k]]  # [P, 3]
    for c in range(3):
      design = np.stack([x[:, c], np.ones(len(x))], axis=1)
      coef = np.linalg.lstsq(design, y[:, c], rcond=None)[0]
      out[k][fg[k], c] = design @ coef
  return np.clip(out, 0.0, 1.0)


def oracle_gain(images: np.ndarray, targets: np.ndarray, masks: np.ndarray, cell: int) -> np.ndarray:
  """The foreground times a per-channel gain constant over cell x cell blocks, the ratio of the
  targets' to the images' block sums (images, targets [N, H, W, 3] in [0, 1], H and W divisible
  by cell) -> [N, H, W, 3] in [0, 1]: a shading correction at that resolution, from the truth."""
  images, targets = np.asarray(images, np.float64), np.asarray(targets, np.float64)
  m = (np.asarray(masks, np.float64) > 0.5)[..., None]
  n, h, w, _ = images.shape
  if h % cell or w % cell:
    raise ValueError(f"oracle_gain: {h}x{w} images are not divisible into {cell}-pixel cells")
  block = lambda x: x.reshape(n, h // cell, cell, w // cell, cell, 3).sum(axis=(2, 4))
  gain = block(targets * m) / np.maximum(block(images * m), 1e-6)
  gain = np.repeat(np.repeat(gain, cell, axis=1), cell, axis=2)
  return np.clip(np.where(m, images * gain, images), 0.0, 1.0)
