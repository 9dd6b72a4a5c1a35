"""A minimal stand-in for nerfcast.model / nerfcast.losses (tests only).

Same interface as the real model (NerfCastConfig, NerfCastModel(config,
num_images, reference_image, rngs=...), model(rays, rng=, train=,
compute_dtype=) -> dict, compute_losses(outputs, batch, config)); used only
while the real model is not importable. `install()` registers it.
"""
import dataclasses
import sys
import types

import gin
import jax
import jax.numpy as jnp
from flax import nnx


def _real_model_present() -> bool:
  try:
    import nerfcast.model  # noqa: F401
    import nerfcast.losses  # noqa: F401
    return True
  except ImportError:
    return False


@dataclasses.dataclass(frozen=True)
class NerfCastConfig:
  appearance: str = "shading_embedding"
  reflections: bool = True
  cast_reflections: bool = True
  bounded_box: bool = False
  num_samples: int = 16
  hidden: int = 32
  num_freqs: int = 4
  embedding_size: int = 4


def _encode(x, num_freqs):
  freqs = 2.0 ** jnp.arange(num_freqs)
  xb = x[..., None, :] * freqs[:, None]
  return jnp.concatenate([x, jnp.sin(xb).reshape(*x.shape[:-1], -1), jnp.cos(xb).reshape(*x.shape[:-1], -1)], -1)


class NerfCastModel(nnx.Module):
  def __init__(self, config, num_images, reference_image, *, rngs):
    self.config = config
    self.reference_image = reference_image
    d_in = 3 + 6 * config.num_freqs
    self.l1 = nnx.Linear(d_in, config.hidden, rngs=rngs)
    self.l2 = nnx.Linear(config.hidden, config.hidden, rngs=rngs)
    self.sigma = nnx.Linear(config.hidden, 1, rngs=rngs)
    extra = 3 + (config.embedding_size if config.appearance != "none" else 0)
    self.rgb = nnx.Linear(config.hidden + extra, 3, rngs=rngs)
    self.embed = nnx.Param(jnp.zeros((num_images, config.embedding_size)))

  def __call__(self, rays, *, rng, train, compute_dtype=jnp.float32):
    c = self.config
    o, d = rays["origins"], rays["directions"]
    near, far = rays["near"], rays["far"]
    u = (jnp.arange(c.num_samples) + 0.5) / c.num_samples
    if train:
      u = u + (jax.random.uniform(rng, (o.shape[0], c.num_samples)) - 0.5) / c.num_samples
    t = near + (far - near) * u
    x = o[:, None] + t[..., None] * d[:, None]
    h = jax.nn.relu(self.l1(_encode(x, c.num_freqs)))
    h = jax.nn.relu(self.l2(h))
    sigma = jax.nn.softplus(self.sigma(h)[..., 0] + 1.0)
    feats = [h, jnp.broadcast_to(d[:, None], x.shape)]
    if c.appearance != "none":
      ids = jnp.where(train, rays["image_ids"], self.reference_image)
      feats.append(jnp.broadcast_to(self.embed[...][ids][:, None], x.shape[:2] + (c.embedding_size,)))
    rgb = jax.nn.sigmoid(self.rgb(jnp.concatenate(feats, -1)))
    delta = (far - near) / c.num_samples
    alpha = 1.0 - jnp.exp(-sigma * delta)
    trans = jnp.exp(-jnp.concatenate([jnp.zeros_like(sigma[:, :1]), jnp.cumsum(sigma * delta, -1)[:, :-1]], -1))
    w = alpha * trans
    acc = w.sum(-1)
    n = -x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)
    normals = (w[..., None] * n).sum(1)
    return {"rgb": (w[..., None] * rgb).sum(1), "acc": acc, "depth": (w * t).sum(-1) / jnp.maximum(acc, 1e-6),
            "normals": normals, "normals_pred": normals}


def compute_losses(outputs, batch, config):
  err = outputs["rgb"] - batch["rgb"]
  data = jnp.mean(jnp.sqrt(err ** 2 + 1e-6))
  mse = jnp.mean(err ** 2)
  return data, {"loss": data, "mse": mse}


def install():
  """Registers the stand-in as nerfcast.model / nerfcast.losses unless the real ones exist."""
  if _real_model_present():
    return False
  gin.external_configurable(NerfCastConfig, "NerfCastConfig")
  for name, attrs in (("model", {"NerfCastConfig": NerfCastConfig, "NerfCastModel": NerfCastModel}),
                      ("losses", {"compute_losses": compute_losses})):
    module = types.ModuleType(f"nerfcast.{name}")
    module.__dict__.update(attrs)
    sys.modules[f"nerfcast.{name}"] = module
    import nerfcast
    setattr(nerfcast, name, module)
  return True
