"""The relight trainer's tests at a tiny size: the real UNet and VAE, small.

TINY_UNET and TINY_VAE are relight.unet's and relight.vae's own modules at a few
thousand parameters (16 px images -> 8 x 8 latents; attention dense, the simplest
program to compile). TINY_RUN is a whole staged run on them: the VAE, the latent
scale, and two denoiser stages. gin_bindings() hands the same run to the train CLI,
so a subprocess compiles the programs an in-process run does, and the run's persistent
compilation cache (the root conftest.py) lets the runs of one pytest session reuse them.

`python tests/relight/relight_tiny.py ARGS` is `python -m relight.train ARGS` with
RELIGHT_TEST_BATCH_DELAY seconds of sleep before each batch (so a test can signal a
run mid-stage); the model is the one the bindings select, nothing is swapped in.
"""
import csv
import functools
import json
import sys
from pathlib import Path

import jax
import numpy as np

from eval import compile_level
from relight.unet import UNetConfig
from relight.vae import VAEConfig

# The VAE downsamples by 2 (8 x 8 latents); the UNet has one level (every block kind, no
# resampling): a second level made the denoiser step's compile ten times longer (~90 s on
# 2 loaded cores against ~9 s), and the trainer tests compile it on several meshes.
TINY_UNET_ARGS = dict(channels=(16,), attention_levels=(True,), head_dim=16, norm_groups=8,
                      context_dim=16, attention_impl="xla")
TINY_VAE_ARGS = dict(channels=(8, 8), norm_groups=8, mid_attention=False)
TINY_UNET = UNetConfig(**TINY_UNET_ARGS)
TINY_VAE = VAEConfig(**TINY_VAE_ARGS)

# The trainer tests' run: VAE 2 steps, then N=2 for 5 steps, then N=4 for 5 steps (long enough
# for test_checkpoint to signal a run in stage 1 and kill it in stage 2; conftest.tiny_run runs it once).
# A checkpoint every 4 steps, plus those at each stage end (a save of the tiny state's 1,079
# arrays took 1.4 s before relight.checkpoint packed the small ones, 0.1 s since).
TINY_LR = 3e-3  # every stage's
TINY_RUN = dict(stages=[{"frames": 2, "steps": 5, "lr": TINY_LR}, {"frames": 4, "steps": 5, "lr": TINY_LR}],
                vae_stage={"steps": 2, "lr": TINY_LR, "frames": 2}, batch_size=8, image_size=16,
                ema_decay=0.9, checkpoint_every=4, progress=False, seed=3,
                unet_config=TINY_UNET, vae_config=TINY_VAE)
# The tests' own jits of a whole step of the tiny models (a few runs each) compile at LLVM -O0,
# as relight's trainer compiles those steps for a stage of few steps (train.compile_step,
# eval.compile_level): the same program, compiled in about two thirds of the time.
jit_step = functools.partial(jax.jit, compiler_options=compile_level.O0)
STAGE1_END = TINY_RUN["vae_stage"]["steps"] + TINY_RUN["stages"][0]["steps"]  # 7
TOTAL_STEPS = STAGE1_END + TINY_RUN["stages"][1]["steps"]  # 12
# The xdist group of the modules that share conftest.tiny_run (one worker makes it once).
SHARED_RUN_GROUP = "relight_tiny_run"
# The model configs as the train CLI gets them: (gin name, fields, the config they build).
CONFIG_BINDINGS = {"unet_config": ("UNetConfig", TINY_UNET_ARGS, TINY_UNET),
                   "vae_config": ("VAEConfig", TINY_VAE_ARGS, TINY_VAE)}


def gin_bindings(dataset, **overrides):
  """TINY_RUN (with overrides) as gin bindings for the train CLI; the model configs
  as @UNetConfig() / @VAEConfig() with their fields bound."""
  run = dict(TINY_RUN, **overrides)
  bindings = [f"train.dataset = {str(dataset)!r}"]
  for key, value in run.items():
    if key not in CONFIG_BINDINGS:
      bindings.append(f"train.{key} = {value!r}")
      continue
    name, args, config = CONFIG_BINDINGS[key]
    if value != config:
      raise ValueError(f"gin_bindings: {key} must be the tiny config, got {value}")
    bindings.append(f"train.{key} = @{name}()")
    bindings += [f"{name}.{field} = {arg!r}" for field, arg in args.items()]
  return bindings


def write_toy_dataset(root, *, num_scenes=3, num_train=6, size=32):
  """A datagen-format dataset of toy spheres with real relit_gt targets.

  Each scene's frame k is lit by light k (eval.toy_scene); its relit_gt image is
  the same view shaded under the reference frame's light (light 0).
  """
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


def read_losses(run_dir):
  with open(f"{run_dir}/loss.csv") as f:
    return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def final_params(run_dir, step=None, like=None):
  """Numpy params/EMA/opt of a run's checkpoint (the latest by default); `like` (a state
  of the same structure) restores it into that structure, on one device, else nested dicts
  and lists (relight.checkpoint.Checkpointer.restore_host)."""
  from relight.checkpoint import Checkpointer
  ckpt = Checkpointer(f"{run_dir}/checkpoints", save_every=1, use_async=False)
  step = ckpt.latest_step() if step is None else step
  if like is None:
    state, record = ckpt.restore_host(step)
  else:
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), like)
    state, record = ckpt.restore(step, target)
  ckpt.close()
  return jax.tree.map(np.asarray, state), record


def assert_trained_alike(got, want, *, lr, steps, rtol=1e-4, outlier_fraction=1e-3):
  """Train states of two runs of the same training that sum in another order (another
  mesh, several hosts) agree, but for rare elements.

  Adam moves each parameter by about lr per step whatever its gradient's size, so where a
  gradient is a rounding-level zero the two runs may step it differently: parameters and
  EMA differ by up to a few percent of lr (atol: 3% of lr) and an element may end up to
  lr * steps away. Adam's moments (mu, nu) agree within 0.1% of the largest entry of that
  moment over the model (a bias ahead of a GroupNorm has a zero gradient: its moments are
  rounding noise). Elements beyond those tolerances must be rare (outlier_fraction of all);
  the steps and Adam's counts are equal.
  """
  assert int(got["step"]) == int(want["step"])
  field = lambda s, name: s[name] if isinstance(s, dict) else getattr(s, name)
  total = outliers = 0

  def compare(la, lb, atol, bound=None):
    nonlocal total, outliers
    assert len(la) == len(lb) > 0
    for a, b in zip(la, lb):
      a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
      assert a.shape == b.shape
      diff = np.abs(a - b)
      assert bound is None or np.all(diff <= bound), f"an entry {diff.max():.3g} apart (> lr * steps)"
      total += a.size
      outliers += int(np.sum(diff > atol + rtol * np.abs(b)))

  for part in ("vae", "unet"):
    for key in ("params", "ema"):
      compare(jax.tree.leaves(got[part][key]), jax.tree.leaves(want[part][key]), 0.03 * lr, lr * steps)
    adam_got, adam_want = got[part]["opt"][-1], want[part]["opt"][-1]  # train.optimizer: (clip, adam)
    assert int(field(adam_got, "count")) == int(field(adam_want, "count"))
    for moment in ("mu", "nu"):
      la, lb = jax.tree.leaves(field(adam_got, moment)), jax.tree.leaves(field(adam_want, moment))
      compare(la, lb, 1e-3 * max(float(np.abs(np.asarray(b)).max()) for b in lb))
  assert outliers <= outlier_fraction * total, f"{outliers} of {total} entries differ beyond tolerance"


def run_cli(argv=None):
  """The train CLI, each batch RELIGHT_TEST_BATCH_DELAY seconds late (tests/common/late_batches)."""
  import late_batches
  from relight import data, train
  return late_batches.run(train.main, data.SceneBatchIterator, "next_local", "RELIGHT_TEST_BATCH_DELAY", argv)


if __name__ == "__main__":
  sys.path.append(str(Path(__file__).resolve().parents[1] / "common"))  # late_batches, as conftest does
  sys.exit(run_cli())
