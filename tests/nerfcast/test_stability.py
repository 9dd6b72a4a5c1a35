"""Stiff and degenerate cases: outputs AND gradients stay finite, with no nan_to_num.

All cases run through the same compiled train step of the tiny bounded-box
model (nerfcast_tiny), with parameters edited to force each situation.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import nerfcast_tiny as tiny
from nerfcast import render

pytestmark = pytest.mark.xdist_group('nerfcast_model')

MAIN = tiny.config(**tiny.BOX, normal_field=True)  # cpu_small's normal field on every path


def _edit(state, fn):
  """Apply fn(model) to a copy of the model given by state; return the new state."""
  graphdef, _, _ = tiny.train_step(MAIN)
  model = nnx.merge(graphdef, jax.tree.map(jnp.array, state))
  fn(model)
  return nnx.split(model)[1]


def _run(state, rays=None, batch=None, dtype='float32'):
  _, _, step = tiny.train_step(MAIN, dtype)
  rays = tiny.orbit_rays() if rays is None else rays
  batch = tiny.target_batch() if batch is None else batch
  loss, stats, out, grads = step(state, rays, batch, jax.random.PRNGKey(7))
  assert bool(jnp.isfinite(loss)), stats
  assert tiny.all_finite(out), 'non-finite outputs'
  assert tiny.all_finite(grads), 'non-finite gradients'
  return out, grads


def _set_density_bias(value):
  def fn(m):
    for mlp in [m.field.mlp] + [p.mlp for p in m.proposals]:
      mlp.out.bias[...] = mlp.out.bias[...].at[0].set(value)
  return fn


def test_densities_up_to_1e6():
  _, state, _ = tiny.train_step(MAIN)
  out, _ = _run(_edit(state, _set_density_bias(1e6)))
  hit = np.asarray(out['acc']) > 0
  assert hit.sum() >= tiny.NUM_RAYS // 2  # most orbit rays enter the box
  np.testing.assert_allclose(np.asarray(out['acc'])[hit], 1., atol=1e-5)
  for h in out['ray_history']:
    assert float(jnp.max(jnp.sum(h['weights'], -1))) <= 1. + 1e-6
  # Renderer alone: 1e6 next to 0 and 1e-6, all finite with exact saturation.
  density = jnp.array([[0., 1e6, 1e-6, 1e6]])
  tdist = jnp.array([[0., 0.1, 0.2, 0.3, 0.4]])
  g = jax.jacrev(lambda d: render.compute_alpha_weights(d, tdist)[0])(density)
  assert bool(jnp.all(jnp.isfinite(g)))


def test_all_empty_rays():
  _, state, _ = tiny.train_step(MAIN)
  out, _ = _run(_edit(state, _set_density_bias(-1e4)))
  np.testing.assert_array_equal(out['acc'], 0.)
  np.testing.assert_allclose(out['rgb'], 1.)  # white background of the box config
  np.testing.assert_array_equal(out['normals'], 0.)  # no rendered normal without density


def test_rays_missing_the_box():
  _, state, _ = tiny.train_step(MAIN)
  rays = tiny.orbit_rays()
  away = -rays['directions']  # from radius 3, pointing away from the box
  out, _ = _run(state, dict(rays, directions=away))
  np.testing.assert_array_equal(out['acc'], 0.)
  np.testing.assert_allclose(out['rgb'], 1.)


def test_zero_length_normals_in_empty_space():
  _, state, _ = tiny.train_step(MAIN)

  def zero_grids(m):
    for g in [m.field.grid] + [p.grid for p in m.proposals]:
      g.tables[...] = jnp.zeros_like(g.tables[...])
  out, grads = _run(_edit(state, zero_grids))
  # Constant density: its gradient is exactly zero, so are the normals (not NaN).
  np.testing.assert_array_equal(out['ray_history'][-1]['normals'], 0.)
  np.testing.assert_array_equal(out['normals'], 0.)
  assert float(jnp.max(out['acc'])) > 0


def test_grazing_reflections():
  _, state, _ = tiny.train_step(MAIN)

  def fixed_normal(m):
    # Shading normals = +y everywhere; rays travel along +x: d . n = 0 exactly.
    m.shading_mlp.out.kernel[...] = jnp.zeros_like(m.shading_mlp.out.kernel[...])
    m.shading_mlp.out.bias[...] = jnp.array([0., 1., 0.])
  r = tiny.NUM_RAYS
  ys = jnp.linspace(-0.9, 1., r)  # the last ray skims the top face of the box
  rays = dict(tiny.orbit_rays(), origins=jnp.stack([jnp.full((r,), -3.), ys, jnp.zeros(r)], -1),
              directions=jnp.tile(jnp.array([[1., 0., 0.]]), (r, 1)))
  out, _ = _run(_edit(state, fixed_normal), rays)
  hit = np.asarray(out['acc']) > 1e-4
  assert hit.sum() > r // 2
  np.testing.assert_allclose(np.asarray(out['reflected_dirs'])[hit], [[1., 0., 0.]] * hit.sum(),
                             atol=1e-5)


def test_bf16_compute_f32_params():
  _, state, _ = tiny.train_step(MAIN)
  rays = tiny.orbit_rays()
  out16, grads16 = _run(state, rays, dtype='bfloat16')
  out32, _ = _run(state, rays)
  leaves = jax.tree.leaves(nnx.to_pure_dict(grads16))
  assert all(x.dtype == jnp.float32 for x in leaves)
  assert out16['rgb'].dtype == jnp.float32
  np.testing.assert_allclose(out16['rgb'], out32['rgb'], atol=0.05)
  np.testing.assert_allclose(out16['acc'], out32['acc'], atol=0.05)
