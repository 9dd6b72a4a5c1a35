"""Blockwise / splash attention against a float64 numpy softmax attention."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relight import attention as attn


def naive_attention(q, k, v, kv_lengths=None, mask=None):
  """float64 numpy reference; rows with no admissible key are 0."""
  q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
  b, lq, h, d = q.shape
  lk = k.shape[1]
  s = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(d)
  ok = np.ones((b, h, lq, lk), bool)
  if kv_lengths is not None:
    ok &= (np.arange(lk)[None] < np.asarray(kv_lengths)[:, None])[:, None, None, :]
  if mask is not None:
    ok &= np.asarray(mask)
  out = np.zeros((b, h, lq, v.shape[-1]))
  for idx in np.ndindex(b, h, lq):
    row = ok[idx]
    if row.any():
      w = np.exp(s[idx][row] - s[idx][row].max())
      out[idx] = (w / w.sum()) @ v[idx[0], row, idx[1]]
  return out.transpose(0, 2, 1, 3)


def jnp_naive(q, k, v, kv_lengths, mask):
  """Differentiable dense reference (explicit softmax, not jax.nn's)."""
  s = jnp.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
  lk = k.shape[1]
  ok = jnp.ones(s.shape, bool)
  if kv_lengths is not None:
    ok &= (jnp.arange(lk)[None] < kv_lengths[:, None])[:, None, None, :]
  if mask is not None:
    ok &= mask
  s = jnp.where(ok, s, -1e30)
  p = jnp.where(ok, jnp.exp(s - s.max(-1, keepdims=True)), 0.0)
  p = p / jnp.maximum(p.sum(-1, keepdims=True), 1e-30)
  return jnp.einsum("bhqk,bkhd->bqhd", p, v)


@pytest.fixture(scope="module")
def qkv():
  rng = np.random.default_rng(0)
  b, lq, lk, h, d = 2, 37, 53, 3, 8
  make = lambda *s: jnp.asarray(rng.normal(size=s) * 2.0, jnp.float32)
  return make(b, lq, h, d), make(b, lk, h, d), make(b, lk, h, d), rng


def _masks(rng, masking):
  lengths = jnp.array([20, 0]) if masking in ("lengths", "both") else None  # scene 1: no keys
  mask = None
  if masking in ("dense", "both"):
    mask = jnp.asarray(rng.random((2, 3, 37, 53)) > 0.4).at[0, 1, 5].set(False)  # empty row
  return lengths, mask


@pytest.mark.parametrize("masking", ["none", "lengths", "dense", "both"])
def test_blockwise_equals_naive(qkv, masking):
  q, k, v, rng = qkv
  lengths, mask = _masks(rng, masking)
  f = jax.jit(lambda q, k, v, n, m: attn.blockwise_attention(
      q, k, v, kv_lengths=n, mask=m, block_q=16, block_k=16))
  out = f(q, k, v, lengths, mask)
  np.testing.assert_allclose(np.asarray(out), naive_attention(q, k, v, lengths, mask),
                             atol=2e-5, rtol=1e-4)
  if mask is not None:
    assert np.all(np.asarray(out)[0, 5, 1] == 0)  # fully masked row -> exactly 0


def test_blockwise_gradient_equals_dense_gradient(qkv):
  q, k, v, rng = qkv
  lengths, mask = _masks(rng, "both")
  weights = jnp.asarray(rng.normal(size=q.shape), jnp.float32)
  loss = lambda f: lambda q, k, v: jnp.sum(f(q, k, v) * weights)
  got = jax.jit(jax.grad(loss(lambda q, k, v: attn.blockwise_attention(
      q, k, v, kv_lengths=lengths, mask=mask, block_q=16, block_k=16)), (0, 1, 2)))(q, k, v)
  want = jax.grad(loss(lambda q, k, v: jnp_naive(q, k, v, lengths, mask)), (0, 1, 2))(q, k, v)
  for g, w in zip(got, want):
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-4, rtol=1e-3)


def test_large_logits_and_bf16_are_finite(qkv):
  q, k, v, _ = qkv
  f = jax.jit(lambda q, k, v, n: attn.blockwise_attention(q, k, v, kv_lengths=n, block_q=16,
                                                          block_k=16))
  out = f(q * 300.0, k * 300.0, v, None)
  np.testing.assert_allclose(np.asarray(out), naive_attention(q * 300.0, k * 300.0, v),
                             atol=1e-3)
  out16 = f(*(a.astype(jnp.bfloat16) for a in (q, k, v)), jnp.array([53, 1]))
  assert out16.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(out16, np.float32),
                             naive_attention(q, k, v, [53, 1]), atol=0.1)


def test_dispatch_picks_backend():
  assert jax.default_backend() == "cpu"
  assert attn.select_implementation(jnp.float32, 64) == "blockwise"
  assert attn.select_implementation(jnp.bfloat16, 64, backend="gpu") == "cudnn"
  assert attn.select_implementation(jnp.float32, 64, backend="gpu") == "blockwise"
  assert attn.select_implementation(jnp.bfloat16, 160, backend="gpu") == "blockwise"
  assert attn.select_implementation(jnp.bfloat16, 64, backend="tpu") == "splash"
  # The default call on this machine runs (and equals) the blockwise path.
  rng = np.random.default_rng(1)
  q = jnp.asarray(rng.normal(size=(1, 40, 2, 8)), jnp.float32)
  np.testing.assert_allclose(np.asarray(attn.attention(q, q, q, kv_lengths=jnp.array([7]))),
                             naive_attention(q, q, q, [7]), atol=2e-5)


def test_splash_path_traces_and_matches_in_interpreter():
  """The TPU kernel cannot run here; trace it, and run it in the Pallas interpreter."""
  rng = np.random.default_rng(2)
  q, k, v = (jnp.asarray(rng.normal(size=(1, 128, 2, 128)), jnp.float32) for _ in range(3))
  lengths = jnp.array([77])
  jaxpr = jax.make_jaxpr(lambda q, k, v: attn.splash_attention(q, k, v, kv_lengths=lengths))(
      q, k, v)
  assert "pallas_call" in str(jaxpr)
  out = attn.splash_attention(q, k, v, kv_lengths=lengths, interpret=True, block=128)
  np.testing.assert_allclose(np.asarray(out), naive_attention(q, k, v, [77]), atol=1e-4)
  with pytest.raises(ValueError, match="multiple of 128"):
    attn.splash_attention(q[:, :100], k[:, :100], v[:, :100])


def test_splash_request_falls_back_where_the_kernel_cannot_take_the_shapes():
  """The UNet asks every attention for the TPU's kernel: its cross-attention (a view's
  tokens to 16 pose tokens) and small levels must take the blockwise path, not raise."""
  rng = np.random.default_rng(3)
  q = jnp.asarray(rng.normal(size=(1, 40, 2, 8)), jnp.float32)
  k, v = (jnp.asarray(rng.normal(size=(1, 16, 2, 8)), jnp.float32) for _ in range(2))
  assert not attn.splash_fits(40, 16) and not attn.splash_fits(100, 100) and attn.splash_fits(256, 256)
  jaxpr = str(jax.make_jaxpr(lambda q, k, v: attn.attention(q, k, v, implementation="splash"))(q, k, v))
  assert "pallas_call" not in jaxpr
  np.testing.assert_allclose(np.asarray(attn.attention(q, k, v, implementation="splash")),
                             naive_attention(q, k, v, None), atol=2e-5)


def test_splash_with_views_split_over_the_mesh_matches_the_reference():
  """With a scene's views split over the mesh's 'views' axis (eval.sharding), each shard's
  queries attend to every view's keys (gathered): the same attention, and gradients, as
  the float64 reference on the whole sequence, with the reference view's keys cut off."""
  from eval import sharding
  rng = np.random.default_rng(5)
  b, views, tokens, h, d = 2, 4, 128, 1, 64
  q, k, v = (jnp.asarray(rng.normal(size=(b, views * tokens, h, d)), jnp.float32) for _ in range(3))
  lengths = jnp.array([views * tokens, (views - 1) * tokens])  # scene 1: its last view dropped
  mesh = sharding.make_mesh(8, 1, views=views)
  assert dict(mesh.shape) == {"data": 2, "fsdp": 1, "views": 4}
  seq = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(sharding.BATCH_AXES, sharding.VIEWS_AXIS))
  q, k, v = (jax.device_put(a, seq) for a in (q, k, v))
  loss = lambda q, k, v: jnp.sum(jnp.sin(attn.splash_attention(q, k, v, kv_lengths=lengths, interpret=True,
                                                               block=128)))
  with jax.set_mesh(mesh):
    out = jax.jit(lambda q, k, v: attn.splash_attention(q, k, v, kv_lengths=lengths, interpret=True,
                                                        block=128))(q, k, v)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v)
  assert out.sharding.spec[:2] == (sharding.BATCH_AXES, sharding.VIEWS_AXIS)  # stays split
  np.testing.assert_allclose(np.asarray(out), naive_attention(q, k, v, np.asarray(lengths)), atol=2e-4)
  ref_loss = lambda q, k, v: jnp.sum(jnp.sin(jnp_naive(q, k, v, lengths, None)))
  want = jax.grad(ref_loss, argnums=(0, 1, 2))(*(jax.device_get(a) for a in (q, k, v)))
  for g, w in zip(grads, want):
    np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=2e-4)
