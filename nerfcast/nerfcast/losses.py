"""Training losses of the NeRF-Casting model. Each weight is a NerfCastConfig knob.

* rgb: Charbonnier sqrt((x - y)^2 + eps^2), mean over rays and channels.
* interlevel: mip-NeRF 360 outer-measure loss between each proposal level and
  the (stop-gradient) final weights, in normalised spacing s.
* distortion: mip-NeRF 360 distortion of the final weights in s.
* normal tie: asymmetric stop-gradient tie of predicted / shading normals and
  density normals (ref_utils.predicted_normal_loss).
* orientation: Ref-NeRF back-facing penalty on `orientation_target` normals;
  sample weights stopped (it must shape normals, not erase density).
* mask (only if the batch has 'mask'): mean (acc - mask)^2.
"""
import jax
import jax.numpy as jnp

from eval import metrics as eval_metrics
from nerfcast import ref_utils
from nerfcast import stepfun


def charbonnier(x, y, eps):
  return jnp.mean(jnp.sqrt((x - y)**2 + eps**2))


def compute_losses(outputs, batch, config):
  """-> (total loss scalar, stats dict of named (weighted) terms plus mse/psnr)."""
  c = config
  hist = outputs['ray_history']
  final = hist[-1]
  target = batch['rgb'].astype(jnp.float32)
  stats = {}
  stats['rgb'] = c.rgb_weight * charbonnier(outputs['rgb'], target, c.charbonnier_eps)
  mse = jnp.mean((outputs['rgb'] - target)**2)
  s_final = jax.lax.stop_gradient(final['sdist'])
  w_final = jax.lax.stop_gradient(final['weights'])
  inter = jnp.zeros((), jnp.float32)
  for h in hist[:-1]:
    inter = inter + jnp.mean(jnp.sum(stepfun.lossfun_outer(s_final, w_final, h['sdist'],
                                                           h['weights']), -1))
  stats['interlevel'] = c.interlevel_weight * inter
  stats['distortion'] = c.distortion_weight * jnp.mean(
      stepfun.lossfun_distortion(final['sdist'], final['weights']))
  stats['normal_tie'] = jnp.mean(ref_utils.predicted_normal_loss(
      final['weights'], final['normals'], final['normals_pred'], c.normal_pred_weight,
      c.normal_density_weight))
  stats['orientation'] = c.orientation_weight * jnp.mean(ref_utils.orientation_loss(
      jax.lax.stop_gradient(final['weights']), final[c.orientation_target],
      outputs['directions']))
  if 'mask' in batch:
    mask = batch['mask'].astype(jnp.float32).reshape(outputs['acc'].shape)
    stats['mask'] = c.mask_weight * jnp.mean((outputs['acc'] - mask)**2)
  total = sum(stats.values())
  stats['mse'] = mse
  stats['psnr'] = eval_metrics.mse_to_psnr(jnp.maximum(mse, 1e-10))
  stats['total'] = total
  return total, stats
