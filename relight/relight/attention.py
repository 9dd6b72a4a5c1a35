"""Memory-linear multi-head attention with one backend per platform.

Layout everywhere: q [B, Lq, H, D], k and v [B, Lk, H, D] (the layout of
`jax.nn.dot_product_attention`). Two kinds of masking:

* `kv_lengths` [B] int: keys at positions >= kv_lengths[b] are ignored. This
  is the mask the multiview UNet needs (the reference view's keys are moved to
  the end of the key sequence and cut off when the reference is dropped), and
  every backend supports it without materialising an Lq x Lk array.
* `mask` bool [B, 1|H, Lq, Lk] (True = may attend): dense, so O(Lq*Lk)
  memory; for small problems and tests, blockwise/xla backends only.

A query row with no admissible key returns exactly 0 (and zero gradients),
never NaN.

Backends (`implementation=None` picks by `jax.default_backend()`):
* "blockwise": online-softmax over key blocks, queries in blocks too, with a
  flash-attention style custom VJP (the backward recomputes the probabilities
  from the saved log-sum-exp), so activations are O(L*D), not O(L^2). CPU
  default; also the GPU fallback when cuDNN cannot take the inputs.
* "cudnn": `jax.nn.dot_product_attention(implementation="cudnn")`, GPU only,
  bf16/fp16 with head dim a multiple of 8 and <= 128.
* "splash": the Pallas TPU splash-attention kernel; padding of the key
  sequence is expressed with segment ids. Can only run on a TPU (or in the
  Pallas interpreter); here it is traced, and compiled for abstract TPU
  topologies by relight.sizing. Shapes it cannot take (Lq != Lk, or not a
  multiple of 128: cross-attention, small levels) use blockwise instead.
* "xla": the plain dense reference (`jax.nn.dot_product_attention`), O(L^2).
"""
import functools
import logging
import math

import jax
import jax.numpy as jnp

_NEG = -1e30  # Finite "minus infinity": exp(_NEG - m) == 0 and no inf - inf.
_log = logging.getLogger(__name__)


def select_implementation(dtype=jnp.float32, head_dim=64, backend=None):
  """The backend `attention` uses for these inputs on `backend` (default: current)."""
  backend = backend or jax.default_backend()
  if backend == "tpu":
    return "splash"
  if backend in ("gpu", "cuda", "rocm"):
    dtype = jnp.dtype(dtype)
    if dtype in (jnp.bfloat16, jnp.float16) and head_dim % 8 == 0 and head_dim <= 128:
      return "cudnn"
    return "blockwise"
  return "blockwise"


def attention(q, k, v, *, kv_lengths=None, mask=None, implementation=None,
              block_q=256, block_k=256):
  """Softmax attention softmax(q k^T / sqrt(D)) v.

  Args:
    q: [B, Lq, H, D]; k, v: [B, Lk, H, D].
    kv_lengths: optional int [B]; keys at index >= kv_lengths[b] are masked.
    mask: optional bool [B|1, H|1, Lq, Lk], True where attending is allowed.
    implementation: None (by backend), "blockwise", "cudnn", "splash", "xla".
    block_q, block_k: block sizes of the blockwise backend.
  Returns:
    [B, Lq, H, D] in q's dtype.
  """
  impl = implementation or select_implementation(q.dtype, q.shape[-1])
  if mask is not None and impl in ("cudnn", "splash"):
    _log.info("attention: dense mask given, %s cannot take it; using blockwise", impl)
    impl = "blockwise"
  if impl == "splash" and not splash_fits(q.shape[1], k.shape[1], _context_views()):
    # The UNet's cross-attention (a view's tokens to its few pose tokens) and small
    # levels: the kernel needs Lq == Lk, a multiple of 128.
    _log.info("attention: Lq=%d, Lk=%d do not fit splash; using blockwise", q.shape[1], k.shape[1])
    impl = "blockwise"
  if impl == "blockwise":
    return blockwise_attention(q, k, v, kv_lengths=kv_lengths, mask=mask,
                               block_q=block_q, block_k=block_k)
  if impl == "xla":
    return _dense_attention(q, k, v, kv_lengths, mask)
  if impl == "cudnn":
    return _cudnn_attention(q, k, v, kv_lengths)
  if impl == "splash":
    return splash_attention(q, k, v, kv_lengths=kv_lengths)
  raise ValueError(f"attention: unknown implementation {impl!r}")


def _dense_attention(q, k, v, kv_lengths, mask):
  """Dense reference; rows without admissible keys give 0."""
  b, lq, h, _ = q.shape
  lk = k.shape[1]
  allowed = jnp.ones((b, 1, lq, lk), bool)
  if kv_lengths is not None:
    allowed = allowed & (jnp.arange(lk)[None, :] < kv_lengths[:, None])[:, None, None, :]
  if mask is not None:
    allowed = allowed & mask
  out = jax.nn.dot_product_attention(q, k, v, mask=jnp.broadcast_to(allowed, (b, h, lq, lk)))
  any_key = jnp.any(allowed, axis=-1)  # [B, H|1, Lq]
  return jnp.where(jnp.moveaxis(any_key, 1, 2)[..., None], out, 0).astype(q.dtype)


def _cudnn_attention(q, k, v, kv_lengths):
  if kv_lengths is None:
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
  lengths = kv_lengths.astype(jnp.int32)
  out = jax.nn.dot_product_attention(q, k, v, implementation="cudnn",
                                     key_value_seq_lengths=jnp.maximum(lengths, 1))
  # A zero-length key set is not expressible in cuDNN: give the defined 0.
  return jnp.where((lengths > 0)[:, None, None, None], out, 0).astype(q.dtype)


def splash_fits(lq: int, lk: int, views: int = 1) -> bool:
  """Whether the splash kernel takes these sequence lengths (self-attention, a multiple of
  128), with the queries split `views` ways (the mesh's 'views' axis) in multiples of 128."""
  return lq == lk and lq % (128 * views) == 0


def _context_views() -> int:
  """How many ways the context mesh splits a scene's views (1 without a 'views' axis)."""
  from eval import sharding as sharding_lib
  return sharding_lib.views_parallelism(jax.sharding.get_abstract_mesh())


def splash_attention(q, k, v, *, kv_lengths=None, block=512, interpret=False):
  """Pallas TPU splash attention; key padding via segment ids.

  Requires Lq == Lk, a multiple of 128 (blocks shrink to fit). Runs on TPU, or
  anywhere with `interpret=True` (slow; for checking). On a mesh whose 'views'
  axis splits a scene's views, each shard attends with its own views' queries to
  every view's keys and values (gathered over 'views'; the sequence is view-major).
  """
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as sk
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sm
  b, lq, h, d = q.shape
  lk = k.shape[1]
  if not splash_fits(lq, lk, _context_views()):
    raise ValueError(f"splash_attention: needs Lq == Lk, a multiple of 128 per 'views' shard; got {lq}, {lk} "
                     f"split {_context_views()} ways")
  scale = 1.0 / math.sqrt(d)
  lengths = jnp.full((b,), lk, jnp.int32) if kv_lengths is None else kv_lengths.astype(jnp.int32)

  def per_shard(q, k, v, lengths):
    lq_shard = q.shape[1]  # lq, or lq / views: this shard's views' queries
    bq, bk = math.gcd(block, lq_shard), math.gcd(block, lk)
    sizes = sk.BlockSizes(block_q=bq, block_kv=bk, block_kv_compute=bk,
                          block_q_dkv=bq, block_kv_dkv=bk, block_kv_dkv_compute=bk,
                          block_q_dq=bq, block_kv_dq=bk)
    mask = sm.MultiHeadMask([sm.FullMask((lq_shard, lk)) for _ in range(h)])
    kernel = sk.make_splash_mha_single_device(mask, block_sizes=sizes, interpret=interpret)
    qh, kh, vh = (jnp.swapaxes(x, 1, 2) for x in (q * scale, k, v))  # [B, H, L, D]
    # Query segment 1 attends only keys of segment 1 (the valid prefix).
    kv_seg = (jnp.arange(lk)[None] < lengths[:, None]).astype(jnp.int32)
    q_seg = jnp.ones(kv_seg.shape[:1] + (lq_shard,), jnp.int32)
    out = jax.vmap(lambda a, bb, c, qs, ks: kernel(a, bb, c, segment_ids=sk.SegmentIds(qs, ks)))(
        qh, kh, vh, q_seg, kv_seg)
    out = jnp.where((lengths > 0)[:, None, None, None], out, 0)
    return jnp.swapaxes(out, 1, 2).astype(q.dtype)

  return _over_shards(per_shard, b)(q, k, v, lengths)


def _over_shards(fn, batch: int):
  """fn on each device's slice of the batch axis (and of the query sequence, over
  'views'), when traced under a mesh (jax.set_mesh).

  A Mosaic kernel cannot be partitioned by XLA: on a mesh it must be called per
  shard. The batch (scenes) is split over the mesh's batch axes (eval.sharding),
  a scene's views over 'views': the queries stay split, the keys and values are
  gathered whole. Without a context mesh (one device, tests, interpret mode) fn
  runs as is.
  """
  from eval import sharding as sharding_lib
  mesh = jax.sharding.get_abstract_mesh()
  axes = tuple(a for a in sharding_lib.BATCH_AXES if a in (mesh.axis_names or ()))
  ways = math.prod(mesh.shape[a] for a in axes) if axes else 1
  views = _context_views()
  if ways == 1 and views == 1:
    return fn
  if batch % ways:
    raise ValueError(f"splash_attention: batch {batch} is not divisible by the mesh's {ways} batch shards")
  P = jax.sharding.PartitionSpec
  whole = P(axes or None)
  queries = P(axes or None, sharding_lib.VIEWS_AXIS) if views > 1 else whole
  return jax.shard_map(fn, mesh=mesh, in_specs=(queries, whole, whole, whole), out_specs=queries,
                       check_vma=False)


# ----------------------------------------------------------------------------
# Blockwise online-softmax attention with a memory-linear custom VJP.


def _pad_to(x, axis, multiple):
  pad = (-x.shape[axis]) % multiple
  if pad == 0:
    return x
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, pad)
  return jnp.pad(x, widths)


def blockwise_attention(q, k, v, *, kv_lengths=None, mask=None, block_q=256, block_k=256):
  """Blockwise attention, O((Lq + Lk) * D) memory in forward and backward."""
  b, lq, h, d = q.shape
  lk = k.shape[1]
  bq, bk = min(block_q, lq), min(block_k, lk)
  lengths = (jnp.full((b,), lk, jnp.int32) if kv_lengths is None
             else jnp.minimum(kv_lengths.astype(jnp.int32), lk))
  # [B, H, L, D] blocks; padded keys are cut by `lengths`, padded queries dropped.
  qh = _pad_to(jnp.swapaxes(q, 1, 2), 2, bq)
  kh = _pad_to(jnp.swapaxes(k, 1, 2), 2, bk)
  vh = _pad_to(jnp.swapaxes(v, 1, 2), 2, bk)
  if mask is not None:
    mask = jnp.broadcast_to(mask, (b, mask.shape[1], lq, lk))
    mask = _pad_to(_pad_to(mask, 2, bq), 3, bk)
  out = _flash(qh, kh, vh, lengths, mask, bq, bk)
  return jnp.swapaxes(out[:, :, :lq], 1, 2).astype(q.dtype)


def _block_scores(qb, kb, lengths, maskb, k_start, scale):
  """Scores [B, H, bq, bk] (f32) and the admissible set for one block pair."""
  s = jnp.einsum("bhqd,bhkd->bhqk", qb, kb, preferred_element_type=jnp.float32) * scale
  k_idx = k_start + jnp.arange(kb.shape[2])
  ok = (k_idx[None, :] < lengths[:, None])[:, None, None, :]
  if maskb is not None:
    ok = ok & maskb
  return jnp.where(ok, s, _NEG), ok


def _slice(x, axis, start, size):
  return jax.lax.dynamic_slice_in_dim(x, start, size, axis)


def _mask_block(mask, qi, kj, bq, bk):
  if mask is None:
    return None
  return _slice(_slice(mask, 2, qi * bq, bq), 3, kj * bk, bk)


def _forward(q, k, v, lengths, mask, bq, bk):
  """Returns out [B,H,Lq,D] (f32) and log-sum-exp [B,H,Lq] (_NEG for empty rows)."""
  scale = 1.0 / math.sqrt(q.shape[-1])
  nq, nk = q.shape[2] // bq, k.shape[2] // bk

  def one_q_block(qi):
    qb = _slice(q, 2, qi * bq, bq)

    def step(carry, kj):
      m, l, acc = carry
      kb, vb = _slice(k, 2, kj * bk, bk), _slice(v, 2, kj * bk, bk)
      s, ok = _block_scores(qb, kb, lengths, _mask_block(mask, qi, kj, bq, bk), kj * bk, scale)
      m_new = jnp.maximum(m, s.max(-1))
      p = jnp.where(ok, jnp.exp(s - m_new[..., None]), 0.0)
      corr = jnp.exp(m - m_new)
      l = l * corr + p.sum(-1)
      acc = acc * corr[..., None] + jnp.einsum(
          "bhqk,bhkd->bhqd", p.astype(vb.dtype), vb, preferred_element_type=jnp.float32)
      return (m_new, l, acc), None

    init = (jnp.full(qb.shape[:3], _NEG, jnp.float32), jnp.zeros(qb.shape[:3], jnp.float32),
            jnp.zeros(qb.shape[:3] + (v.shape[-1],), jnp.float32))
    (m, l, acc), _ = jax.lax.scan(step, init, jnp.arange(nk))
    nonempty = l > 0
    out = acc / jnp.where(nonempty, l, 1.0)[..., None]
    lse = jnp.where(nonempty, m + jnp.log(jnp.where(nonempty, l, 1.0)), _NEG)
    return out, lse

  out, lse = jax.lax.map(one_q_block, jnp.arange(nq))  # [nq, B, H, bq, ...]
  out = jnp.moveaxis(out, 0, 2).reshape(q.shape[:2] + (nq * bq, v.shape[-1]))
  lse = jnp.moveaxis(lse, 0, 2).reshape(q.shape[:2] + (nq * bq,))
  return out, lse


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _flash(q, k, v, lengths, mask, bq, bk):
  return _forward(q, k, v, lengths, mask, bq, bk)[0]


def _flash_fwd(q, k, v, lengths, mask, bq, bk):
  out, lse = _forward(q, k, v, lengths, mask, bq, bk)
  return out, (q, k, v, lengths, mask, out, lse)


def _flash_bwd(bq, bk, res, g):
  q, k, v, lengths, mask, out, lse = res
  scale = 1.0 / math.sqrt(q.shape[-1])
  nq, nk = q.shape[2] // bq, k.shape[2] // bk
  g = g.astype(jnp.float32)
  delta = jnp.sum(g * out, -1)  # [B, H, Lq]

  def probs(qi, kj):
    """p = softmax probabilities and dS for block (qi, kj)."""
    qb, kb, vb = _slice(q, 2, qi * bq, bq), _slice(k, 2, kj * bk, bk), _slice(v, 2, kj * bk, bk)
    gb, lb, db = _slice(g, 2, qi * bq, bq), _slice(lse, 2, qi * bq, bq), _slice(delta, 2, qi * bq, bq)
    s, ok = _block_scores(qb, kb, lengths, _mask_block(mask, qi, kj, bq, bk), kj * bk, scale)
    p = jnp.where(ok, jnp.exp(s - lb[..., None]), 0.0)
    dp = jnp.einsum("bhqd,bhkd->bhqk", gb, vb.astype(jnp.float32))
    ds = p * (dp - db[..., None])
    return qb, kb, gb, p, ds

  def dq_block(qi):
    def step(acc, kj):
      _, kb, _, _, ds = probs(qi, kj)
      return acc + jnp.einsum("bhqk,bhkd->bhqd", ds, kb.astype(jnp.float32)) * scale, None
    init = jnp.zeros(q.shape[:2] + (bq, q.shape[-1]), jnp.float32)
    return jax.lax.scan(step, init, jnp.arange(nk))[0]

  def dkv_block(kj):
    def step(acc, qi):
      dk, dv = acc
      qb, _, gb, p, ds = probs(qi, kj)
      dv = dv + jnp.einsum("bhqk,bhqd->bhkd", p, gb)
      dk = dk + jnp.einsum("bhqk,bhqd->bhkd", ds, qb.astype(jnp.float32)) * scale
      return (dk, dv), None
    init = (jnp.zeros(k.shape[:2] + (bk, k.shape[-1]), jnp.float32),
            jnp.zeros(v.shape[:2] + (bk, v.shape[-1]), jnp.float32))
    return jax.lax.scan(step, init, jnp.arange(nq))[0]

  def unblock(x, n, size):
    return jnp.moveaxis(x, 0, 2).reshape(x.shape[1:3] + (n * size, x.shape[-1]))

  dq = unblock(jax.lax.map(dq_block, jnp.arange(nq)), nq, bq)
  dk, dv = jax.lax.map(dkv_block, jnp.arange(nk))
  dk, dv = unblock(dk, nk, bk), unblock(dv, nk, bk)
  return (dq.astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype), None, None)


_flash.defvjp(_flash_fwd, _flash_bwd)
