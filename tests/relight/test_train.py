"""The trainer on the real UNet and VAE at a tiny size: sharded (data x fsdp) equals unsharded
(restore on a smaller mesh: test_checkpoint's SIGTERM test), stage transitions continue params and optimizer state,
the denoiser step trains classifier-free guidance, bf16 option."""
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import relight_tiny
from relight import data as data_lib
from relight import losses
from relight import schedule
from relight import train

# One worker runs this module with test_checkpoint and test_multihost (conftest.tiny_run).
pytestmark = pytest.mark.xdist_group(relight_tiny.SHARED_RUN_GROUP)
RUN = relight_tiny.TINY_RUN
STAGE1_END = relight_tiny.STAGE1_END  # the VAE stage, then denoiser stage 1 (2 frames)
TOTAL = relight_tiny.TOTAL_STEPS


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
  return tiny_dataset


@pytest.fixture(scope="module")
def one_device_run(tiny_run):
  return tiny_run.dir, tiny_run.result


def tree_close(a, b, rtol=2e-5, atol=2e-6):
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  assert len(la) == len(lb)
  for x, y in zip(la, lb):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def test_eight_devices_with_fsdp_and_views_match_one(dataset, tiny_run, tmp_path):
  """The batch split over 8 devices (data 2 x fsdp 2), the parameters sharded 2-way over
  'fsdp' and each scene's 2 frames split 2-way over 'views': through the VAE stage and
  denoiser stage 1, the same losses and training as on one device."""
  state1, out1 = tiny_run.stage1_state, tiny_run.dir
  import relight.mesh as m
  old = m.MIN_FSDP_SIZE
  m.MIN_FSDP_SIZE = 16  # shard even the tiny model's small kernels
  try:
    out8 = tmp_path / "run8"
    r8 = train.train(out8, dataset=dataset, num_devices=8, fsdp=2, views=2, stop_at_step=STAGE1_END, **RUN)
  finally:
    m.MIN_FSDP_SIZE = old
  assert r8["step"] == STAGE1_END
  assert r8["mesh"].devices.size == 8 and dict(r8["mesh"].shape) == {"data": 2, "fsdp": 2, "views": 2}
  unet = r8["state"]["unet"]
  kernel = unet["params"]["conv_in"]["kernel"]
  assert "fsdp" in tuple(kernel.sharding.spec)
  assert kernel.addressable_shards[0].data.size == kernel.size // 2
  adam = unet["opt"][-1]  # train.optimizer: (clip, adam); its moments and the EMA split alike
  for moment in (adam["mu"] if isinstance(adam, dict) else adam.mu, adam["nu"] if isinstance(adam, dict) else adam.nu,
                 unet["ema"]):
    assert moment["conv_in"]["kernel"].sharding.spec == kernel.sharding.spec
  l1, l8 = relight_tiny.read_losses(out1)[:STAGE1_END], relight_tiny.read_losses(out8)
  assert [s for s, _ in l8] == [s for s, _ in l1] == list(range(1, STAGE1_END + 1))
  np.testing.assert_allclose([v for _, v in l8], [v for _, v in l1], rtol=2e-5)
  relight_tiny.assert_trained_alike(jax.device_get(r8["state"]), state1, lr=relight_tiny.TINY_LR,
                                    steps=STAGE1_END)
  # The run really trained: the denoiser's parameters moved.
  p0 = train.split_params(train.build_models(RUN["unet_config"], RUN["vae_config"], RUN["seed"])[0])[1]
  assert max(np.abs(np.asarray(a) - np.asarray(b)).max()
             for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(state1["unet"]["params"]))) > 1e-4


def numpy_adam(params, grads, mu, nu, count, lr, clip, b1=0.9, b2=0.999, eps=1e-8):
  """One clip + Adam step in numpy (the reference for the trainer's update)."""
  leaves = [np.asarray(g, np.float64) for g in grads]
  norm = np.sqrt(sum((g ** 2).sum() for g in leaves))
  scale = min(1.0, clip / norm)
  out = []
  for p, g, m, v in zip(params, leaves, mu, nu):
    g = g * scale
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    mhat, vhat = m / (1 - b1 ** (count + 1)), v / (1 - b2 ** (count + 1))
    out.append(p - lr * mhat / (np.sqrt(vhat) + eps))
  return out


def test_stage_transition_continues_params_and_optimizer(dataset, tiny_run, tmp_path):
  # The run stopped at the end of denoiser stage 1 takes the first stage-2 step.
  out = tmp_path / "stages"
  shutil.copytree(tiny_run.stage1_dir, out)
  before, record = relight_tiny.final_params(out, STAGE1_END, like=tiny_run.stage1_state)
  assert record["stage"] == 1 and record["frames"] == 2
  after = train.train(out, dataset=dataset, num_devices=1, stop_at_step=STAGE1_END + 1, **RUN)
  after = jax.device_get(after["state"])
  adam = before["unet"]["opt"][1]  # (clip state, adam state), restored as tiny_run.stage1_state's structure
  denoiser_steps = RUN["stages"][0]["steps"]
  assert int(adam.count) == denoiser_steps  # the denoiser steps so far
  assert int(np.asarray(after["unet"]["opt"][1].count)) == denoiser_steps + 1  # continued, not reset

  # The reference: gradients of stage 2's first batch at the stage-1 params.
  unet, vae = train.build_models(RUN["unet_config"], RUN["vae_config"], RUN["seed"])
  ugraph, _, urest = train.split_params(unet)
  vgraph, _, vrest = train.split_params(vae)
  it = data_lib.SceneBatchIterator(data_lib.dataset_scene_paths(dataset), global_batch=8, frames=4,
                                   image_size=16, seed=RUN["seed"])
  it.restore(record["data"])
  batch = jax.tree.map(jnp.asarray, it.next_local())
  assert batch["inputs"].shape[1] == 4  # stage 2's N
  fns = train.StepFns(ugraph, urest, vgraph, vrest, None, None, schedule.NoiseSchedule(), 0.9, 0, 0.0, jnp.float32)

  @relight_tiny.jit_step  # one program: the real UNet op by op would compile each op
  def reference_grads(unet_params, vae_params):
    latent_batch = fns.encode(vae_params, batch, record["latent_scale"])
    loss = lambda p: losses.diffusion_loss(nnx.merge(ugraph, p, urest), latent_batch,
                                           train.step_rng(RUN["seed"], STAGE1_END), fns.schedule,
                                           drop_prob=RUN.get("drop_prob", 0.1))[0]
    return jax.grad(loss)(unet_params)

  grads = reference_grads(before["unet"]["params"], before["vae"]["ema"])
  treedef = jax.tree.structure(before["unet"]["params"])
  want = numpy_adam(jax.tree.leaves(before["unet"]["params"]), jax.tree.leaves(grads),
                    jax.tree.leaves(adam.mu), jax.tree.leaves(adam.nu), denoiser_steps,
                    RUN["stages"][1]["lr"], 1.0)
  tree_close(after["unet"]["params"], jax.tree.unflatten(treedef, want), rtol=1e-4, atol=1e-6)
  # The VAE is frozen in denoiser stages.
  tree_close(after["vae"], before["vae"], rtol=0, atol=0)


def test_init_from_starts_a_new_run_at_another_runs_weights(dataset, one_device_run, tmp_path):
  """A fine-tuning run (init_from) begins at step 0 of its own plan from the source run's latest
  parameters and latent scale: at learning rate 0 its parameters stay the source's exactly, and
  its pixel-space options are recorded."""
  source, result = one_device_run
  want, want_record = relight_tiny.final_params(source, like=result["state"])
  out = tmp_path / "ft"
  run = dict(RUN, vae_stage={"steps": 0, "lr": 0.0, "frames": 1},
             stages=[{"frames": 2, "steps": 2, "lr": 0.0}])
  got = train.train(out, dataset=dataset, num_devices=1, init_from=source, residual_latents=True,
                    pixel_residual=True, pixel_loss_weight=1.0, max_noise_fraction=0.5, **run)
  got_state, got_record = relight_tiny.final_params(out, like=got["state"])
  assert got["step"] == 2 and got_record["latent_scale"] == want_record["latent_scale"]
  assert got_record["init_from"] == str(source.absolute()) and got_record["init_from_step"] == TOTAL
  assert got_record["pixel_residual"] is True
  tree_close(got_state["unet"]["params"], want["unet"]["params"], rtol=0, atol=0)
  tree_close(got_state["vae"], want["vae"], rtol=0, atol=0)
  with pytest.raises(ValueError, match="no VAE stage"):
    train.train(tmp_path / "ft2", dataset=dataset, num_devices=1, init_from=source, **RUN)


def test_init_from_an_export_starts_at_its_weights_and_refuses_other_models(dataset, one_device_run, tmp_path):
  """init_from an inference export (relight.cli export: float16 EMA weights): the new run's
  parameters and EMA are the file's weights in float32 (at learning rate 0 they stay so), its
  latent scale the export's; an export of other model configs is refused before the run
  folder is written."""
  import dataclasses
  import json
  from relight import cli
  from relight import export as export_lib
  source, result = one_device_run
  exported = cli.export(source, tmp_path / "export")
  record = json.loads((exported / export_lib.EXPORT_FILE).read_text())
  with np.load(exported / export_lib.PARAMS_FILE) as npz:  # the file itself is the reference
    on_disk = {k: npz[k].astype(np.float32) for k in npz.files}
  run = dict(RUN, vae_stage={"steps": 0, "lr": 0.0, "frames": 1}, stages=[{"frames": 2, "steps": 2, "lr": 0.0}])
  out = tmp_path / "ft"
  got = train.train(out, dataset=dataset, num_devices=1, init_from=exported, residual_latents=True, **run)
  got_state, got_record = relight_tiny.final_params(out, like=got["state"])
  assert got["step"] == 2 and got_record["latent_scale"] == record["latent_scale"]
  assert got_record["init_from"] == str(exported.absolute())
  for name in ("unet", "vae"):
    for part in ("params", "ema"):
      flat = export_lib.flat(got_state[name][part])
      assert set(flat) == {k[len(name):] for k in on_disk if k.startswith(name + "/")}
      for key, value in flat.items():  # the EMA's update d x + (1 - d) x rounds in the last bit
        np.testing.assert_allclose(value, on_disk[name + key], rtol=0 if part == "params" else 1e-6,
                                   atol=0, err_msg=f"{name} {part} {key}")
  other = dataclasses.replace(RUN["unet_config"], channels=(32,))
  with pytest.raises(train.InputError, match="unet_config"):
    train.train(tmp_path / "ft_other", dataset=dataset, num_devices=1, init_from=exported,
                **dict(run, unet_config=other))
  assert not (tmp_path / "ft_other").exists()
  with pytest.raises(train.InputError, match="neither a training run"):
    train.train(tmp_path / "ft_none", dataset=dataset, num_devices=1, init_from=tmp_path, **run)
  # Only the export's VAE (init_from_models): a UNet of other widths starts from its own seed's
  # init, the one a run without init_from builds (train.build_models), the VAE from the file.
  # No step is run (stop_at_step 0): the run's state is the one it starts from.
  got = train.train(tmp_path / "ft_vae", dataset=dataset, num_devices=1, init_from=exported,
                    init_from_models=("vae",), stop_at_step=0, **dict(run, unet_config=other))
  assert got["step"] == 0 and got["latent_scale"] == record["latent_scale"]
  for part in ("params", "ema"):
    for key, value in export_lib.flat(got["state"]["vae"][part]).items():
      np.testing.assert_array_equal(value, on_disk["vae" + key], err_msg=f"vae {part} {key}")
  fresh_unet, _ = train.build_models(other, RUN["vae_config"], RUN["seed"])
  fresh = export_lib.flat(train.split_params(fresh_unet)[1])
  got_unet = export_lib.flat(got["state"]["unet"]["params"])
  assert set(got_unet) == set(fresh)
  for key, value in got_unet.items():
    np.testing.assert_array_equal(value, fresh[key], err_msg=key)
  with pytest.raises(train.InputError, match="export the run first"):
    train.train(tmp_path / "ft_run", dataset=dataset, num_devices=1, init_from=source,
                init_from_models=("vae",), **run)
  assert not (tmp_path / "ft_run").exists()


def test_denoiser_step_trains_guidance_by_masking_the_reference(dataset, one_device_run):
  # CFG training: a scene whose reference is dropped sees nothing of the reference view
  # (the UNet masks its keys), so the step's loss and update, carried by the other views,
  # stay the same when the reference's input and target images change. Kept, they change.
  _, r1 = one_device_run
  state = jax.device_get(r1["state"])
  unet, vae = train.build_models(RUN["unet_config"], RUN["vae_config"], RUN["seed"])
  (ugraph, _, urest), (vgraph, _, vrest) = train.split_params(unet), train.split_params(vae)
  tx = train.optimizer(1.0)
  it = data_lib.SceneBatchIterator(data_lib.dataset_scene_paths(dataset), global_batch=2, frames=4,
                                   image_size=16, seed=RUN["seed"])
  batch = jax.tree.map(jnp.asarray, it.next_local())
  flipped = dict(batch, inputs=batch["inputs"].at[:, 0].multiply(-1), targets=batch["targets"].at[:, 0].multiply(-1))

  @relight_tiny.jit_step  # drop_prob traced: one program for both settings
  def step(batch, drop_prob):
    fns = train.StepFns(ugraph, urest, vgraph, vrest, tx, tx, schedule.NoiseSchedule(), RUN["ema_decay"],
                        0.0, drop_prob, jnp.float32)
    new, metrics = fns.denoiser_step(state, batch, train.step_rng(0, 7), jnp.float32(1e-3),
                                     jnp.float32(r1["latent_scale"]))
    return metrics["loss"], new["unet"]["params"]

  for drop_prob, same in ((1.0, True), (0.0, False)):
    loss, params = step(batch, drop_prob)
    loss_flipped, params_flipped = step(flipped, drop_prob)
    if same:
      np.testing.assert_allclose(float(loss_flipped), float(loss), rtol=1e-5)
      tree_close(params_flipped, params, rtol=2e-5, atol=2e-6)
    else:  # the reference is seen: the same checks fail, the parameters' by far
      assert abs(float(loss_flipped) - float(loss)) > 1e-5 * float(loss), (float(loss), float(loss_flipped))
      moved = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params_flipped)))
      assert moved > 50 * 2e-6, moved


def test_bf16_compute_trains_finite(dataset, tmp_path):
  # One denoiser stage on one device: the VAE step's program is the f32 runs' (compiled once).
  run = dict(RUN, stages=[dict(RUN["stages"][0], steps=3)])
  r = train.train(tmp_path / "bf16", dataset=dataset, num_devices=1, compute_dtype="bfloat16", **run)
  assert np.isfinite(r["loss"])
  assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(jax.device_get(r["state"])))
  assert r["state"]["unet"]["params"]["conv_in"]["kernel"].dtype == jnp.float32  # master weights f32
