"""Neural fields: MLPs, the proposal density fields and the final field.

Every field maps world-space multisamples (means [..., M, 3], isotropic stds
[..., M, 1]) to grid coordinates in [0, 1]^3 through either the scene
contraction or the bounded object box (`SceneSpace`), reads the hash grid with
Zip-NeRF's erf down-weighting, and runs a small MLP. Parameters are float32;
`compute_dtype` casts activations and kernels (bf16 compute, f32 params).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from nerfcast import coord
from nerfcast import grid as grid_lib
from nerfcast import math as nmath


class Dense(nnx.Module):
  """Linear layer with f32 params, computed in `compute_dtype`."""

  def __init__(self, in_dim, out_dim, *, rngs: nnx.Rngs, bias_init=0.):
    init = jax.nn.initializers.he_uniform()
    self.kernel = nnx.Param(init(rngs.params(), (in_dim, out_dim), jnp.float32))
    self.bias = nnx.Param(jnp.full((out_dim,), bias_init, jnp.float32))

  def __call__(self, x, compute_dtype=jnp.float32):
    x = x.astype(compute_dtype)
    return x @ self.kernel[...].astype(compute_dtype) + self.bias[...].astype(compute_dtype)


class MLP(nnx.Module):
  """`depth` hidden ReLU layers of `width`, then a linear output layer."""

  def __init__(self, in_dim, width, depth, out_dim, *, rngs: nnx.Rngs, out_bias_init=0.):
    dims = [in_dim] + [width] * depth
    self.hidden = nnx.List([Dense(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
    self.out = Dense(dims[-1], out_dim, rngs=rngs, bias_init=out_bias_init)

  def __call__(self, x, compute_dtype=jnp.float32):
    for layer in self.hidden:
      x = jax.nn.relu(layer(x, compute_dtype))
    return self.out(x, compute_dtype)


@dataclasses.dataclass(frozen=True)
class SceneSpace:
  """World -> grid mapping: contraction (unbounded) or the object box (masks)."""
  bounded_box: bool
  box_min: tuple
  box_max: tuple

  def to_grid(self, means, stds):
    """means [..., 3] world, stds [..., 1] world -> grid coords [..., 3], grid stds [..., 1]."""
    if self.bounded_box:
      extent = float(np.mean(np.asarray(self.box_max) - np.asarray(self.box_min)))
      return coord.box_to_grid(means, self.box_min, self.box_max), stds / extent
    contracted = coord.contract(means)
    scale = coord.contract_std_scale(means)
    return (coord.contracted_to_grid(contracted),
            stds * scale / (2. * coord.CONTRACTED_RADIUS))

  def density_mask(self, centers):
    """1 inside the box (always 1 under contraction). [..., 3] -> [...] float."""
    if not self.bounded_box:
      return jnp.ones(centers.shape[:-1], jnp.float32)
    return coord.inside_box(centers, self.box_min, self.box_max).astype(jnp.float32)


def density_activation(raw, kind, bias):
  """Raw (pre-activation) density -> density >= 0, computed in float32."""
  raw = raw.astype(jnp.float32) + bias
  if kind == 'softplus':
    return jax.nn.softplus(raw)
  if kind == 'exp':
    return nmath.safe_exp(raw)
  raise ValueError(f'unknown density_activation {kind!r} (expected "softplus" or "exp")')


class ProposalField(nnx.Module):
  """Hash grid + small MLP -> raw density only (a proposal level)."""

  def __init__(self, grid_kwargs, mlp_width, *, rngs: nnx.Rngs):
    self.grid = grid_lib.HashGrid(**grid_kwargs, rngs=rngs)
    self.mlp = MLP(self.grid.num_features, mlp_width, 1, 1, rngs=rngs)

  def __call__(self, grid_x, grid_stds, compute_dtype=jnp.float32):
    """grid_x [..., M, 3], grid_stds [..., M, 1] -> raw density [...]."""
    feats = self.grid(grid_x, grid_stds, compute_dtype)
    return self.mlp(feats, compute_dtype)[..., 0]


class FinalField(nnx.Module):
  """Hash grid + density MLP -> raw density and a geometry bottleneck per sample."""

  def __init__(self, grid_kwargs, width, bottleneck_width, *, rngs: nnx.Rngs):
    self.grid = grid_lib.HashGrid(**grid_kwargs, rngs=rngs)
    self.mlp = MLP(self.grid.num_features, width, 1, 1 + bottleneck_width, rngs=rngs)

  def __call__(self, grid_x, grid_stds, compute_dtype=jnp.float32):
    """-> raw density [...], bottleneck [..., B]."""
    out = self.mlp(self.grid(grid_x, grid_stds, compute_dtype), compute_dtype)
    return out[..., 0], out[..., 1:]
