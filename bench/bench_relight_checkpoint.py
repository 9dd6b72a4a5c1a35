"""Relight checkpoint bench: save and restore seconds of a train state, relight.checkpoint's
packed layout against orbax writing every array on its own (the layout before packing),
side by side in one process.

  python bench/bench_relight_checkpoint.py                 # the cpu64 model's state
  python bench/bench_relight_checkpoint.py --config tiny   # the test suite's tiny model

The state is the trainer's (relight.train: params, clipped-Adam state and EMA of the UNet and
the VAE, the step), built from the gin config's model configs on one device; saves are
synchronous (the time the async save's thread spends), each into a fresh step folder;
restores lay the state out on the same device. Medians over --reps.
"""
import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from eval import platforms

ROOT = Path(__file__).resolve().parents[1]


def model_configs(config: str):
  from relight.unet import UNetConfig
  from relight.vae import VAEConfig
  if config == "tiny":
    sys.path.insert(0, str(ROOT / "tests" / "relight"))
    import relight_tiny
    return relight_tiny.TINY_UNET, relight_tiny.TINY_VAE
  import gin
  import relight.train  # noqa: F401  (registers the configurables cpu64.gin binds)
  gin.parse_config_files_and_bindings([str(ROOT / "gin_configs" / "relight" / "cpu64.gin")], [],
                                      skip_unknown=True)
  return UNetConfig(), VAEConfig()


def train_state(config: str):
  from relight import train
  unet, vae = train.build_models(*model_configs(config), seed=0)
  tx = train.optimizer(1.0)
  return {"vae": train.init_part(train.split_params(vae)[1], tx),
          "unet": train.init_part(train.split_params(unet)[1], tx), "step": jnp.zeros((), jnp.int32)}


def timed(fn, reps):
  out = []
  for k in range(reps):
    t = time.perf_counter()
    fn(k)
    out.append(time.perf_counter() - t)
  return statistics.median(out)


def main(argv=None):
  platforms.skip_absent_tpu()  # eval.platforms: no libtpu start-up errors on a CPU box
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", choices=["cpu64", "tiny"], default="cpu64")
  parser.add_argument("--reps", type=int, default=3)
  args = parser.parse_args(argv)
  from relight import checkpoint as ckpt_lib

  state = jax.block_until_ready(train_state(args.config))
  leaves = jax.tree.leaves(state)
  small = sum(ckpt_lib._packable(x) for x in leaves)
  print(f"{args.config} train state: {len(leaves)} arrays, {sum(x.nbytes for x in leaves) / 1e6:.1f} MB; "
        f"{small} of them packed (<= {ckpt_lib.PACK_MAX_ELEMENTS} elements, replicated)")
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    packed = ckpt_lib.Checkpointer(Path(tmp) / "packed", save_every=1, max_to_keep=args.reps + 1,
                                   use_async=False)
    save = timed(lambda k: packed.save(k, state, {}), args.reps)
    restore = timed(lambda k: packed.restore(k, abstract), args.reps)
    packed.close()
    rows.append(("packed (relight.checkpoint)", save, restore))
    options = ocp.CheckpointManagerOptions(max_to_keep=args.reps + 1, enable_async_checkpointing=False)
    with ocp.CheckpointManager(Path(tmp) / "per_array", options=options) as mgr:
      save = timed(lambda k: mgr.save(k, args=ocp.args.Composite(state=ocp.args.StandardSave(state))), args.reps)
      restore = timed(lambda k: mgr.restore(k, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract))), args.reps)
    rows.append(("orbax, one array per leaf (before)", save, restore))
  print("| layout | save s | restore s |\n|---|---:|---:|")
  for name, save, restore in rows:
    print(f"| {name} | {save:.2f} | {restore:.2f} |")
  print(f"packed / per-array: save {rows[0][1] / rows[1][1]:.3f}x, restore {rows[0][2] / rows[1][2]:.3f}x")


if __name__ == "__main__":
  main()
