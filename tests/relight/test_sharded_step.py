"""The trainer's denoiser step of the real (tiny) UNet, sharded (data x fsdp over 8 CPU
devices: params, EMA and Adam moments split over 'fsdp'), equals the same step on one
device: loss, gradient norm and every updated leaf."""
import jax
import numpy as np
import pytest
from flax import nnx

from eval import sharding
from relight import sizing, train, unet
from state_compare import assert_same_state

FRAMES, IMAGE, LR = 2, 32, 1e-3


def concrete_args(abstract_args, seed=0):
  """Real values for the step's abstract arguments: host-drawn UNet params, random latents."""
  part, batch, _, _, _ = abstract_args
  cfg = sizing.unet_config("tiny", platform="cpu")
  model = unet.host_init(lambda: unet.MultiviewUNet(cfg, rngs=nnx.Rngs(0)), seed)
  params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
  part = jax.device_get(train.init_part(params, train.optimizer(1.0)))  # host values: jit lays them out
  rng = np.random.default_rng(seed)
  batch = {k: rng.normal(size=v.shape).astype(np.float32) for k, v in batch.items()}
  batch["reference_map"] = np.zeros_like(batch["reference_map"])
  batch["reference_map"][:, 0] = 1.0  # view 0 is each scene's reference
  return part, batch, jax.random.key(3), np.float32(LR), np.int32(5)


def run(devices, fsdp, per_device_batch):
  step, abstract, facts, (mesh, _) = sizing.unet_train_step(config="tiny", fsdp=fsdp, frames=FRAMES, image_size=IMAGE,
                                                    per_device_batch=per_device_batch, devices=devices)
  assert facts["global_batch_scenes"] == 8
  part, batch, key, lr, count = concrete_args(abstract)
  args = (part, batch, jax.device_put(key, sharding.replicated(mesh)), lr, count)
  before = jax.tree.map(np.copy, args[0]["params"])
  part, metrics = step(*args)
  return before, part, metrics


@pytest.mark.slow  # two compiles of the tiny UNet's train step (~1 min each on 2 loaded cores)
def test_fsdp_sharded_step_equals_one_device():
  devices = jax.devices()
  assert len(devices) == 8
  before, one, m1 = run(devices[:1], 1, 8)
  _, many, m8 = run(devices, 4, 1)
  kernels = [x for x in jax.tree.leaves(many["params"]) if x.size >= sharding.MIN_FSDP_SIZE]
  assert kernels and all(x.addressable_shards[0].data.size * 4 == x.size for x in kernels)  # really split
  opt_leaf = max(jax.tree.leaves(many["opt"]), key=lambda x: x.size)
  assert opt_leaf.addressable_shards[0].data.size * 4 == opt_leaf.size  # Adam moments follow the params
  for k in ("loss", "grad_norm"):
    np.testing.assert_allclose(float(m8[k]), float(m1[k]), rtol=2e-5)
  moved = max(float(np.max(np.abs(a - np.asarray(b)))) for a, b in
              zip(jax.tree.leaves(before), jax.tree.leaves(one["params"])))
  assert moved > 1e-5  # the step did update the parameters, so the comparison means something
  assert_same_state(many, one, lr=LR)
