"""Tiny NeRF-Casting model: forward + gradients, embeddings, baselines, a short fit."""
import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

import nerfcast_tiny as tiny
from nerfcast import model as model_lib

pytestmark = pytest.mark.xdist_group('nerfcast_model')

MAIN = tiny.config(**tiny.BOX, normal_field=True)  # cpu_small's normal field on every path


def test_forward_and_grad_shapes_finite_nonzero():
  _, state, step = tiny.train_step(MAIN)
  rays, batch = tiny.orbit_rays(), tiny.target_batch()
  loss, stats, out, grads = step(state, rays, batch, jax.random.PRNGKey(0))
  r = tiny.NUM_RAYS
  for name, shape in [('rgb', (r, 3)), ('acc', (r,)), ('depth', (r,)), ('normals', (r, 3)),
                      ('normals_pred', (r, 3))]:
    assert out[name].shape == shape, name
  assert len(out['ray_history']) == 3
  assert tiny.all_finite(out) and tiny.all_finite(grads) and bool(jnp.isfinite(loss))
  assert set(stats) >= {'rgb', 'interlevel', 'distortion', 'normal_tie', 'orientation', 'mask',
                        'psnr'}
  assert float(jnp.max(out['acc'])) <= 1. + 1e-6
  # Every part of the model receives gradient: grids, proposals, shading, cone decoder.
  g = nnx.to_pure_dict(grads)
  for path in [('field', 'grid', 'tables'), ('proposals', 0, 'grid', 'tables'),
               ('shading_codes',), ('shading_mlp', 'out', 'kernel'),
               ('reflection_mlp', 'out', 'kernel'), ('view_mlp', 'out', 'kernel'),
               ('blend_head', 'kernel'), ('normal_field_mlp', 'out', 'kernel')]:
    leaf = g
    for key in path:
      leaf = leaf[key]
    assert float(jnp.max(jnp.abs(leaf))) > 0, path
  # Only the images present in the batch get shading-code gradient... all 3 are present here.
  assert bool(jnp.all(jnp.any(g['shading_codes'] != 0, -1)))


def test_secondary_feature_grad_only_changes_the_grid_gradient():
  """secondary_feature_grad=False: the same forward pass and the same gradient everywhere except
  the final field (its grid and MLP no longer learn through the secondary samples)."""
  rays, batch = tiny.orbit_rays(), tiny.target_batch()
  key = jax.random.PRNGKey(0)
  grads = {}
  for on in (True, False):
    _, state, step = tiny.train_step(tiny.config(**tiny.BOX, secondary_feature_grad=on))
    loss, _, out, g = step(state, rays, batch, key)
    grads[on] = (float(loss), np.asarray(out['rgb']), nnx.to_pure_dict(g))
  assert grads[True][0] == grads[False][0]
  np.testing.assert_array_equal(grads[True][1], grads[False][1])
  g_on, g_off = grads[True][2], grads[False][2]
  np.testing.assert_allclose(g_on['reflection_mlp']['out']['kernel'], g_off['reflection_mlp']['out']['kernel'],
                             rtol=1e-5, atol=1e-8)
  table_on, table_off = np.asarray(g_on['field']['grid']['tables']), np.asarray(g_off['field']['grid']['tables'])
  assert tiny.all_finite(g_off)
  # Entries reached only by secondary samples get gradient with it on, none with it off.
  assert np.count_nonzero(table_on) > np.count_nonzero(table_off) > 0
  assert not np.allclose(table_on, table_off)


def test_reference_embedding_for_novel_views():
  _, state, step = tiny.train_step(MAIN)
  rays, batch = tiny.orbit_rays(), tiny.target_batch()
  key = jax.random.PRNGKey(3)
  novel = dict(rays, image_ids=jnp.full((tiny.NUM_RAYS,), -1, jnp.int32))
  as_ref = dict(rays, image_ids=jnp.full((tiny.NUM_RAYS,), tiny.REFERENCE_IMAGE, jnp.int32))
  other = dict(rays, image_ids=jnp.zeros((tiny.NUM_RAYS,), jnp.int32))
  out_novel = step(state, novel, batch, key)[2]
  out_ref = step(state, as_ref, batch, key)[2]
  out_other = step(state, other, batch, key)[2]
  np.testing.assert_array_equal(out_novel['rgb'], out_ref['rgb'])
  # A different image's embedding changes its shading normals (per-image n_i(x)).
  hit = out_ref['acc'] > 1e-3
  assert bool(jnp.any(hit))
  assert float(jnp.max(jnp.abs(out_other['normals_pred'] - out_ref['normals_pred']))) > 1e-4


def test_short_fit_reduces_loss():
  _, state, step = tiny.train_step(MAIN)
  rays = tiny.orbit_rays()
  batch = dict(rgb=jnp.tile(jnp.array([[0.8, 0.3, 0.1]]), (tiny.NUM_RAYS, 1)))
  batch['mask'] = jnp.ones((tiny.NUM_RAYS,))
  tx = optax.adam(2e-2)
  opt = tx.init(state)

  @jax.jit
  def update(grads, opt, state):
    updates, opt = tx.update(grads, opt, state)
    return optax.apply_updates(state, updates), opt
  losses = []
  for i in range(25):
    loss, _, _, grads = step(state, rays, batch, jax.random.PRNGKey(i))
    state, opt = update(grads, opt, state)
    losses.append(float(loss))
  assert np.isfinite(losses).all()
  assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize('overrides,absent,present,log_words', [
    (dict(appearance='appearance_embedding'), ['shading_codes'],
     ['appearance_codes', 'reflection_mlp'], ['contraction']),
    (dict(appearance='none', reflections=False), ['shading_codes', 'appearance_codes',
                                                  'reflection_mlp'], ['normal_head'],
     ['reflections off', 'appearance="none"']),
    (dict(cast_reflections=False, per_image_embeddings=False, **tiny.BOX), ['reflection_mlp'],
     ['shading_codes'], ['cone casting skipped', 'embeddings skipped', 'bounded object box']),
])
def test_baselines_and_skips(overrides, absent, present, log_words, caplog):
  cfg = tiny.config(**overrides)
  with caplog.at_level(logging.INFO, logger='nerfcast.model'):
    _, state, fwd = tiny.eval_forward(cfg)
  for word in log_words:
    assert any(word in rec.getMessage() for rec in caplog.records), (word, caplog.records)
  params = nnx.to_pure_dict(state)
  for name in absent:
    assert name not in params, name
  for name in present:
    assert name in params, name
  rays = tiny.orbit_rays(seed=5)
  out = fwd(state, rays)
  assert out['rgb'].shape == (tiny.NUM_RAYS, 3) and tiny.all_finite(out)
  # Test time is deterministic (fixed cone rotation, centred samples).
  np.testing.assert_array_equal(fwd(state, rays)['rgb'], out['rgb'])
  # Without cone casting there is no reflected colour at all.
  assert ('reflected_rgb' in out) == cfg.casts_cones


def test_config_validation():
  with pytest.raises(ValueError, match='appearance'):
    model_lib.NerfCastConfig(appearance='nerfw')
  with pytest.raises(ValueError, match='reference_image'):
    model_lib.NerfCastModel(tiny.config(), 2, 5, rngs=nnx.Rngs(0))


def _hull_rays(num_rays=tiny.NUM_RAYS, zero_every=4):
  """orbit_rays plus hull normals: random unit vectors, zero on every `zero_every`-th ray
  (a ray that misses the hull)."""
  rays = tiny.orbit_rays(num_rays)
  n = np.random.default_rng(7).normal(size=(num_rays, 3))
  n /= np.linalg.norm(n, axis=-1, keepdims=True)
  n[::zero_every] = 0.
  return {**rays, 'hull_normals': jnp.asarray(n, jnp.float32)}, n


def test_hull_normal_prior_reflects_about_the_hull_normal_and_trains_finite():
  """With no residual (normal_residual_scale=0) the predicted normals are the hull normals, the
  view and cone branches reflect about them (numpy reflection), and the normal head gets no
  gradient; rays without a hull normal (zero) render a zero predicted normal, d' = d. Loss and
  gradients stay finite (one train step: a single compile)."""
  rays, n = _hull_rays()
  d = np.asarray(rays['directions'], np.float64)
  cfg = tiny.config(**tiny.BOX, hull_normal_prior=True, normal_residual_scale=0.,
                    view_mlp_view_direction=True)
  _, state, step = tiny.train_step(cfg)
  loss, _, out, grads = step(state, rays, tiny.target_batch(), jax.random.PRNGKey(0))
  assert bool(jnp.isfinite(loss)) and tiny.all_finite(out) and tiny.all_finite(grads)
  has = np.linalg.norm(n, axis=-1) > 0
  # The rendered normal of a ray whose samples all carry n is n where the ray has weight.
  live = has & (np.asarray(out['acc']) > 1e-4)
  assert live.sum() >= 4
  np.testing.assert_allclose(np.asarray(out['normals_pred'])[live], n[live], atol=1e-5)
  want = d - 2. * np.sum(d * n, -1, keepdims=True) * n
  np.testing.assert_allclose(np.asarray(out['reflected_dirs'])[live], want[live], atol=1e-5)
  np.testing.assert_allclose(np.asarray(out['normals_pred'])[~has], 0., atol=1e-7)
  np.testing.assert_allclose(np.asarray(out['reflected_dirs'])[~has], d[~has], atol=1e-6)
  g = nnx.to_pure_dict(grads)
  assert float(jnp.max(jnp.abs(g['shading_mlp']['out']['kernel']))) == 0.
  assert float(jnp.max(jnp.abs(g['view_mlp']['out']['kernel']))) > 0.
  with pytest.raises(ValueError, match='hull_normals'):
    step(state, tiny.orbit_rays(), tiny.target_batch(), jax.random.PRNGKey(0))


def test_normal_field_adds_its_residual_at_the_surface_and_starts_at_zero():
  """normal_field: built last and with a zero output layer, the model renders at init what the
  model without it renders with the same weights. With a constant residual r (output bias r) the
  shading normal is normalize(n_hull + scale * acc * r) and d' reflects about it (numpy), empty
  rays keep d' = d, and the colour's gradient reaches the field. Without reflections (no d') the
  model does not build it."""
  rays, n = _hull_rays()
  d = np.asarray(rays['directions'], np.float64)
  base = tiny.config(**tiny.BOX, hull_normal_prior=True, normal_residual_scale=0.,
                     view_mlp_view_direction=True)  # the hull test's config: its step is compiled
  cfg = dataclasses.replace(base, normal_field=True, normal_field_scale=0.5)
  batch, key = tiny.target_batch(), jax.random.PRNGKey(0)
  _, base_state, base_step = tiny.train_step(base)
  graphdef, state, step = tiny.train_step(cfg)
  base_out = base_step(base_state, rays, batch, key)[2]
  out = step(state, rays, batch, key)[2]
  np.testing.assert_allclose(np.asarray(out['rgb']), np.asarray(base_out['rgb']), rtol=1e-6, atol=1e-7)
  model = nnx.merge(graphdef, jax.tree.map(jnp.array, state))
  r = np.array([0.6, -1.2, 0.9])
  model.normal_field_mlp.out.bias[...] = jnp.asarray(r, jnp.float32)
  _, edited = nnx.split(model)
  loss, _, out, grads = step(edited, rays, batch, key)
  assert bool(jnp.isfinite(loss)) and tiny.all_finite(out) and tiny.all_finite(grads)
  acc = np.asarray(out['acc'], np.float64)[:, None]
  live = acc[:, 0] > 1e-3
  assert live.sum() >= 4 and (live & (np.linalg.norm(n, axis=-1) == 0)).any()
  want_n = n + 0.5 * acc * r
  want_n /= np.linalg.norm(want_n, axis=-1, keepdims=True)
  np.testing.assert_allclose(np.asarray(out['normals_pred'])[live], want_n[live], atol=1e-5)
  want = d - 2. * np.sum(d * want_n, -1, keepdims=True) * want_n
  np.testing.assert_allclose(np.asarray(out['reflected_dirs'])[live], want[live], atol=1e-5)
  empty = acc[:, 0] == 0.
  np.testing.assert_allclose(np.asarray(out['reflected_dirs'])[empty], d[empty], atol=1e-6)
  g = nnx.to_pure_dict(grads)
  assert float(jnp.max(jnp.abs(g['normal_field_mlp']['out']['kernel']))) > 0.
  flat = nnx.eval_shape(lambda: model_lib.NerfCastModel(dataclasses.replace(cfg, reflections=False), 3, 0,
                                                        rngs=nnx.Rngs(0)))
  assert not hasattr(flat, 'normal_grid') and not hasattr(flat, 'normal_field_mlp')


def test_cone_features_in_the_view_mlp_enter_through_their_own_rows_only():
  """cone_features_in_view_mlp: no reflection decoder or blend; the cone features and accumulation
  are the view MLP's last b + 1 inputs. With those rows zeroed the model renders what the model
  without cone casting (cast_reflections=False, another code path) renders with the same weights;
  with them it renders otherwise. One train step has finite loss and gradients, those rows included."""
  cfg = tiny.config(**tiny.BOX, cone_features_in_view_mlp=True, view_mlp_view_direction=True)
  _, state, fwd = tiny.eval_forward(cfg)
  _, state_nocast, fwd_nocast = tiny.eval_forward(dataclasses.replace(cfg, cast_reflections=False))
  state, state_nocast = jax.tree.map(lambda x: x, (state, state_nocast))  # the cached ones stay as made
  params, params_nocast = nnx.to_pure_dict(state), nnx.to_pure_dict(state_nocast)
  assert 'reflection_mlp' not in params and 'blend_head' not in params
  kernel = np.asarray(params['view_mlp']['hidden'][0]['kernel'])
  rows = kernel.shape[0] - np.asarray(params_nocast['view_mlp']['hidden'][0]['kernel']).shape[0]
  assert rows == cfg.bottleneck_width + 1
  rays = tiny.orbit_rays(seed=3)
  out = fwd(state, rays)
  assert float(jnp.max(out['secondary_acc'])) > 1e-3 and tiny.all_finite(out)
  params_nocast = jax.tree.map(np.asarray, params)
  params_nocast['view_mlp']['hidden'][0]['kernel'] = kernel[:-rows]
  nnx.replace_by_pure_dict(state_nocast, params_nocast)
  zeroed = jax.tree.map(np.asarray, params)
  zeroed['view_mlp']['hidden'][0]['kernel'] = np.concatenate([kernel[:-rows], np.zeros_like(kernel[-rows:])])
  nnx.replace_by_pure_dict(state, zeroed)
  want = np.asarray(fwd_nocast(state_nocast, rays)['rgb'])
  np.testing.assert_allclose(np.asarray(fwd(state, rays)['rgb']), want, rtol=1e-5, atol=1e-6)
  assert np.max(np.abs(np.asarray(out['rgb']) - want)) > 1e-4
  _, train_state, step = tiny.train_step(cfg)
  loss, _, train_out, grads = step(train_state, rays, tiny.target_batch(), jax.random.PRNGKey(0))
  assert bool(jnp.isfinite(loss)) and tiny.all_finite(train_out) and tiny.all_finite(grads)
  g_rows = np.asarray(nnx.to_pure_dict(grads)['view_mlp']['hidden'][0]['kernel'])[-rows:]
  assert np.max(np.abs(g_rows)) > 0
