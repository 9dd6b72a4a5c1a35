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
