"""Shared tiny model + compiled train step for test_model.py and test_stability.py.

Compiling the model's forward + double backward costs most of these tests'
time, so each (config, compute dtype) is built and jitted once per process;
both test files carry the same xdist group so they share one worker.

`python tests/nerfcast/nerfcast_tiny.py ARGS` is `python -m nerfcast.train ARGS` with
NERFCAST_TEST_BATCH_DELAY seconds of sleep before each batch (so a test can signal a
run mid-way); the model is the one the gin config selects, nothing is swapped in.
"""
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eval import compile_level
from nerfcast import losses
from nerfcast import model as model_lib

NUM_IMAGES = 3
REFERENCE_IMAGE = 1
NUM_RAYS = 16

TINY = dict(num_samples=(8, 8, 8), grid_levels=3, grid_base_resolution=4, grid_max_resolution=32,
            prop_grid_levels=2, prop_grid_max_resolution=16, density_width=16, bottleneck_width=8,
            prop_mlp_width=8, color_width=16, color_depth=1, shading_embedding_dim=4,
            shading_mlp_width=16, appearance_embedding_dim=4, num_secondary_samples=8,
            dir_enc_degree=2, num_multisamples=3, normal_field_levels=2, normal_field_log2_table=10,
            normal_field_max_resolution=16, normal_field_width=8)
BOX = dict(bounded_box=True, background_rgb=(1., 1., 1.))


def config(**overrides):
  return model_lib.NerfCastConfig(**{**TINY, **overrides})


def orbit_rays(num_rays=NUM_RAYS, radius=3., seed=0):
  """Rays from a sphere of radius `radius` aimed near the origin."""
  rng = np.random.default_rng(seed)
  o = rng.normal(size=(num_rays, 3))
  o = radius * o / np.linalg.norm(o, axis=-1, keepdims=True)
  d = -o + 0.3 * rng.normal(size=(num_rays, 3))
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  return dict(origins=jnp.asarray(o, jnp.float32), directions=jnp.asarray(d, jnp.float32),
              radii=jnp.full((num_rays, 1), 0.01, jnp.float32),
              image_ids=jnp.asarray(np.arange(num_rays) % NUM_IMAGES, jnp.int32),
              near=jnp.full((num_rays, 1), 0.1, jnp.float32),
              far=jnp.full((num_rays, 1), 6., jnp.float32))


def target_batch(num_rays=NUM_RAYS, seed=0):
  rng = np.random.default_rng(seed + 100)
  return dict(rgb=jnp.asarray(rng.uniform(size=(num_rays, 3)), jnp.float32),
              mask=jnp.asarray(rng.uniform(size=num_rays) > 0.5, jnp.float32))


def train_step(cfg, compute_dtype_name='float32'):
  """-> (graphdef, initial state, jitted step(state, rays, batch, key) -> loss, stats, out, grads)."""
  # One cache key however the dtype is passed (lru_cache keys on the call's spelling).
  return _train_step(cfg, compute_dtype_name)


@functools.lru_cache(maxsize=None)
def _train_step(cfg, compute_dtype_name):
  compute_dtype = jnp.dtype(compute_dtype_name)
  model = model_lib.NerfCastModel(cfg, NUM_IMAGES, REFERENCE_IMAGE, rngs=nnx.Rngs(0))
  graphdef, state = nnx.split(model)

  # -O0, as nerfcast's trainer compiles this model's step for a run of few steps
  # (eval.compile_level); the forward below keeps the renderer's level.
  @functools.partial(jax.jit, compiler_options=compile_level.O0)
  def step(state, rays, batch, key):
    def loss_fn(state):
      out = nnx.merge(graphdef, state)(rays, rng=key, train=True, compute_dtype=compute_dtype)
      loss, stats = losses.compute_losses(out, batch, cfg)
      return loss, (stats, out)
    (loss, (stats, out)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state)
    return loss, stats, out, grads
  return graphdef, state, step


@functools.lru_cache(maxsize=None)
def eval_forward(cfg):
  """-> (graphdef, state, jitted forward(state, rays) at test time)."""
  model = model_lib.NerfCastModel(cfg, NUM_IMAGES, REFERENCE_IMAGE, rngs=nnx.Rngs(0))
  graphdef, state = nnx.split(model)
  fwd = jax.jit(lambda state, rays: nnx.merge(graphdef, state)(rays, rng=None, train=False))
  return graphdef, state, fwd


def all_finite(tree):
  return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree)
             if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact))


def run_cli(argv=None):
  """The nerfcast.train CLI, each batch NERFCAST_TEST_BATCH_DELAY seconds late (tests/common/late_batches)."""
  import late_batches
  from nerfcast import data, train
  return late_batches.run(train.main, data.RayBatches, "__next__", "NERFCAST_TEST_BATCH_DELAY", argv)


if __name__ == "__main__":
  sys.path.append(str(Path(__file__).resolve().parents[1] / "common"))  # late_batches, as conftest does
  sys.exit(run_cli())
