"""A minimal stand-in of the relight model interface, for the trainer's tests.

Same signatures as relight.unet / vae / raymap / diffusion, tiny and fast to
compile, so trainer tests (sharding, resume, stages) do not pay the real
UNet's compile time. Views are mixed (mean over N) so N matters.
"""
import dataclasses
import types

import jax
import jax.numpy as jnp
from flax import nnx


@dataclasses.dataclass(frozen=True)
class UNetConfig:
  latent_channels: int = 4
  width: int = 16


@dataclasses.dataclass(frozen=True)
class VAEConfig:
  latent_channels: int = 4
  downsample: int = 8


class KLAutoencoder(nnx.Module):
  def __init__(self, config, *, rngs):
    self.config = config
    p, c = config.downsample, config.latent_channels
    self.enc = nnx.Linear(p * p * 3, 2 * c, rngs=rngs)
    self.dec = nnx.Linear(c, p * p * 3, rngs=rngs)

  def encode(self, x):
    b, h, w, _ = x.shape
    p = self.config.downsample
    x = x.reshape(b, h // p, p, w // p, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, h // p, w // p, -1)
    mean, logvar = jnp.split(self.enc(x), 2, axis=-1)
    return mean, jnp.clip(logvar, -20, 10)

  def decode(self, z):
    b, h, w, _ = z.shape
    p = self.config.downsample
    x = self.dec(z).reshape(b, h, w, p, p, 3).transpose(0, 1, 3, 2, 4, 5)
    return jnp.tanh(x.reshape(b, h * p, w * p, 3))


class MultiviewUNet(nnx.Module):
  def __init__(self, config, *, rngs):
    c, w = config.latent_channels, config.width
    self.inp = nnx.Linear(2 * c + 6 + 1 + 1, w, rngs=rngs)
    self.mix = nnx.Linear(w, w, rngs=rngs)
    self.out = nnx.Linear(w, c, rngs=rngs)

  def __call__(self, noisy, cond, raymaps, reference_map, timesteps, *, drop_reference=None,
               compute_dtype=jnp.float32):
    t = jnp.broadcast_to((timesteps / 1000.0)[:, None, None, None, None], noisy.shape[:-1] + (1,))
    ref = reference_map if drop_reference is None else reference_map * (1 - drop_reference[:, None, None, None, None])
    x = jnp.concatenate([noisy, cond, raymaps, ref, t], -1).astype(compute_dtype)
    h = jax.nn.silu(self.inp(x))
    h = h + self.mix(jnp.mean(h, axis=1, keepdims=True))
    return self.out(jax.nn.silu(h)).astype(noisy.dtype)


class NoiseSchedule:
  def alpha_sigma(self, t):
    a = jnp.cos(0.5 * jnp.pi * t / 1000.0)
    return a, jnp.sqrt(1 - a * a)


def raymaps(c2w, intrinsics, latent_hw, image_hw, ref_index=0):
  rel = jnp.linalg.inv(c2w[ref_index])[None] @ c2w
  h, w = latent_hw
  u = (jnp.arange(w) + 0.5) * image_hw[1] / w
  v = (jnp.arange(h) + 0.5) * image_hw[0] / h
  uu, vv = jnp.meshgrid(u, v)
  x = (uu[None] - intrinsics[:, 0, 2, None, None]) / intrinsics[:, 0, 0, None, None]
  y = -(vv[None] - intrinsics[:, 1, 2, None, None]) / intrinsics[:, 1, 1, None, None]
  d = jnp.stack([x, y, -jnp.ones_like(x)], -1)
  d = jnp.einsum("nij,nhwj->nhwi", rel[:, :3, :3], d)
  d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
  return jnp.concatenate([jnp.broadcast_to(rel[:, None, None, :3, 3], d.shape), d], -1)


def diffusion_loss(unet, batch, rng, schedule, *, drop_prob, compute_dtype=jnp.float32):
  x0 = batch["target_latents"]
  k_t, k_n, k_d = jax.random.split(rng, 3)
  t = jax.random.uniform(k_t, (x0.shape[0],), minval=1.0, maxval=999.0)
  eps = jax.random.normal(k_n, x0.shape)
  a, s = schedule.alpha_sigma(t)
  a, s = a[:, None, None, None, None], s[:, None, None, None, None]
  drop = (jax.random.uniform(k_d, (x0.shape[0],)) < drop_prob).astype(x0.dtype)
  pred = unet(a * x0 + s * eps, batch["cond_latents"], batch["raymaps"], batch["reference_map"], t,
              drop_reference=drop, compute_dtype=compute_dtype)
  loss = jnp.mean((pred - eps) ** 2)
  return loss, {"mse": loss}


def vae_loss(vae, images, rng, *, kl_weight, lpips_fn=None, lpips_weight=1.0):
  mean, logvar = vae.encode(images)
  z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(rng, mean.shape)
  rec = jnp.mean((vae.decode(z) - images) ** 2)
  kl = 0.5 * jnp.mean(mean ** 2 + jnp.exp(logvar) - 1 - logvar)
  return rec + kl_weight * kl, {"rec": rec, "kl": kl}


def sample(unet, cond_latents, raymaps, reference_map, *, sampler="ddim", steps=4, guidance_scale=3.0,
           rng, schedule, clip_x0=None):
  x = jax.random.normal(rng, cond_latents.shape)
  ts = jnp.linspace(999.0, 0.0, steps + 1)
  b = x.shape[0]
  for t0, t1 in zip(ts[:-1], ts[1:]):
    a0, s0 = schedule.alpha_sigma(t0)
    a1, s1 = schedule.alpha_sigma(t1)
    tt = jnp.full((b,), t0)
    e_c = unet(x, cond_latents, raymaps, reference_map, tt)
    e_u = unet(x, cond_latents, raymaps, reference_map, tt, drop_reference=jnp.ones((b,)))
    e = e_u + guidance_scale * (e_c - e_u)
    x0 = (x - s0 * e) / a0
    x = a1 * x0 + s1 * e
  return x


LIB = types.SimpleNamespace(
    UNetConfig=UNetConfig, MultiviewUNet=MultiviewUNet, VAEConfig=VAEConfig, KLAutoencoder=KLAutoencoder,
    raymaps=raymaps, diffusion_loss=diffusion_loss, vae_loss=vae_loss, sample=sample,
    NoiseSchedule=NoiseSchedule)


def install():
  """Uses the stand-in in the trainer; shares compiled programs across the session's runs."""
  import os
  import tempfile
  if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="relight-train-jit-")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  from relight import train
  train.set_model_lib(LIB)


def run_cli(argv=None):
  """`python tests/relight/train_standin.py --out ... --gin_bindings ...`: the train CLI on the stand-in."""
  import os
  import time
  install()
  from relight import data, train
  delay = float(os.environ.get("RELIGHT_TEST_BATCH_DELAY", "0"))
  if delay:  # slows steps so a test can signal the run mid-stage
    next_local = data.SceneBatchIterator.next_local
    data.SceneBatchIterator.next_local = lambda self: (time.sleep(delay), next_local(self))[1]
  return train.main(argv)


if __name__ == "__main__":
  import sys
  sys.exit(run_cli())


def write_toy_dataset(root, *, num_scenes=3, num_train=6, size=32, mirror_every=0):
  """A datagen-format dataset of toy spheres with real relit_gt targets.

  Each scene's frame k is lit by light k (eval.toy_scene); its relit_gt image is
  the same view shaded under the reference frame's light (light 0).
  """
  import json
  from pathlib import Path

  from eval import imageio
  from eval.scene import load_scene, save_scene
  from eval.toy_scene import shade_sphere, write_toy_scene

  root = Path(root)
  entries = []
  for i in range(num_scenes):
    rel = f"scenes/toy_{i:03d}"
    scene = write_toy_scene(root / rel, num_train=num_train, num_test=1, size=size, seed=i)
    ref_light = int(scene.reference.illumination.split("_")[1])
    for frame in scene.frames_in("train"):
      rgb, _ = shade_sphere(frame.camera_to_world, frame.intrinsics, ref_light)
      name = f"relit_gt/{frame.name}.png"
      imageio.write_image(root / rel / name, rgb, color_space="linear")
      frame.extra_images["relit_gt"] = name
    save_scene(scene)
    load_scene(root / rel)
    entries.append({"path": rel, "object": "toy_sphere", "mirror": False, "num_train": num_train,
                    "image_sets": ["relit_gt"], "resolution": size})
  (root / "manifest.json").write_text(json.dumps({"format": "mvrelight-dataset", "version": 1,
                                                  "scenes": entries}))
  return root


# The trainer tests' run: VAE 2 steps, then N=2 for 3 steps, then N=4 for 3 steps.
TINY_RUN = dict(stages=[{"frames": 2, "steps": 3, "lr": 3e-3}, {"frames": 4, "steps": 3, "lr": 3e-3}],
                vae_stage={"steps": 2, "lr": 3e-3, "frames": 2}, batch_size=8, image_size=16,
                ema_decay=0.9, checkpoint_every=2, progress=False, seed=3)


def gin_bindings(dataset, **overrides):
  """TINY_RUN (with overrides) as gin bindings for the train CLI."""
  run = dict(TINY_RUN, **overrides)
  return [f"train.dataset = {str(dataset)!r}"] + [f"train.{k} = {v!r}" for k, v in run.items()]


def read_losses(run_dir):
  import csv
  with open(f"{run_dir}/loss.csv") as f:
    return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def final_params(run_dir, step=None, like=None):
  """Numpy params/EMA/opt of a run's checkpoint; `like` (a state of the same
  structure) gives a one-device target, needed when other processes saved it."""
  import orbax.checkpoint as ocp
  mngr = ocp.CheckpointManager(f"{run_dir}/checkpoints")
  step = mngr.latest_step() if step is None else step
  target = None
  if like is not None:
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), like)
  out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                   record=ocp.args.JsonRestore()))
  mngr.close()
  return jax.tree.map(lambda x: __import__("numpy").asarray(x), out["state"]), out["record"]
