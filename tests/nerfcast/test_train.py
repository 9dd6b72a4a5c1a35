"""Trainer: 1-device vs 8-device parity, kill -9 and SIGTERM resume (also on another
device count), gin errors, run outputs."""
import csv
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import nnx

from eval.toy_scene import write_toy_scene
from nerfcast import data as data_lib
from nerfcast import train as train_lib
from nerfcast.model import NerfCastConfig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
GIN_FILES = [str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin")]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
  root = tmp_path_factory.mktemp("toy") / "scene"
  write_toy_scene(root, num_train=4, num_test=2, size=16)
  return root


def _tiny_model_config():
  train_lib.parse_gin(GIN_FILES, [])
  config = NerfCastConfig()
  train_lib.parse_gin([], [])
  return config


def _params(trainer):
  return jax.tree.map(np.asarray, nnx.to_pure_dict(trainer.state["model"]))


def test_init_model_is_the_eager_init_at_either_compile_level(monkeypatch):
  """init_model's one program (graphdefs kept from its trace, compiled at -O0 at this size or
  at the default level above INIT_O0_MAX_VALUES) gives the model and optimizer that building
  them op by op, unjitted, gives: the same structure, the same values to float rounding."""
  from nerfcast import compile_options
  from nerfcast import model as model_lib
  config, train_config = _tiny_model_config(), train_lib.TrainConfig(seed=5)
  eager = model_lib.NerfCastModel(config, 4, 1, rngs=nnx.Rngs(train_config.seed))
  eager_opt = nnx.Optimizer(eager, train_lib.make_optimizer(train_config), wrt=nnx.Param)
  want = jax.tree.map(np.asarray, (nnx.to_pure_dict(nnx.state(eager)), nnx.to_pure_dict(nnx.state(eager_opt))))
  assert compile_options.init_options(1)["xla_backend_optimization_level"] == 0
  for max_values in (compile_options.INIT_O0_MAX_VALUES, -1):
    monkeypatch.setattr(compile_options, "INIT_O0_MAX_VALUES", max_values)
    model, opt = train_lib.init_model(config, 4, 1, train_config)
    assert isinstance(model, model_lib.NerfCastModel) and (model.num_images, model.reference_image) == (4, 1)
    got = jax.tree.map(np.asarray, (nnx.to_pure_dict(nnx.state(model)), nnx.to_pure_dict(nnx.state(opt))))
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
      assert a.shape == b.shape and a.dtype == b.dtype
      np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  assert "xla_backend_optimization_level" not in compile_options.init_options(2 ** 27)


def test_only_short_runs_compile_their_step_at_O0(toy):
  """compile_options.SMALL_RUN_FLOPS on XLA's cost of the real steps: the tests' tiny model
  (test_tiny.gin) for a 4-step run compiles at -O0; cpu_small's model at its shipped batch
  and schedule (cpu_small.gin) keeps the default level, and so does a tiny run of 10^5 steps."""
  from eval import compile_level
  from nerfcast import compile_options

  def step_flops(files, bindings):
    train_lib.parse_gin([str(ROOT / "gin_configs/nerfcast" / f) for f in files], bindings)
    try:
      configs = train_lib.configs_from_gin()
    finally:
      train_lib.parse_gin([], [])
    cfg = dataclasses.replace(configs["train"], num_devices=1)
    trainer = train_lib.Trainer(toy, train_config=cfg, model_config=configs["model"], load_test=False)
    batch = train_lib.sharding.global_batch(trainer.mesh, trainer.batches.batch(0))
    rng = train_lib.sharding.replicate(trainer.step_rng(0), trainer.mesh)
    return compile_level.lowered_flops(trainer.lower_train_step(batch, rng)), cfg

  def level(flops, steps):
    return compile_level.small_run_options("cpu", flops, steps, compile_options.SMALL_RUN_FLOPS)

  tiny, _ = step_flops(["cpu_small.gin", "test_tiny.gin"], ["TrainConfig.batch_size = 64"])
  small, small_cfg = step_flops(["cpu_small.gin"], [])
  # Independent of the rule: a step's work grows with the rays it traces (64 -> 1024 here).
  assert small_cfg.batch_size == 1024 and small > 8 * tiny > 0
  assert level(tiny, 4) == compile_level.O0
  assert level(tiny, 10 ** 5) is None
  assert level(small, small_cfg.max_steps) is None
  assert compile_level.small_run_options("gpu", tiny, 4, compile_options.SMALL_RUN_FLOPS) is None


def test_one_device_and_eight_device_mesh_agree(toy):
  assert len(jax.devices()) >= 8, "conftest should give 8 CPU devices"
  results = {}
  for n in (1, 8):
    cfg = train_lib.TrainConfig(max_steps=4, batch_size=128, num_devices=n, lr_warmup_steps=1)
    trainer = train_lib.Trainer(toy, train_config=cfg, model_config=_tiny_model_config(), load_test=False)
    assert trainer.mesh.devices.size == n
    losses = [float(trainer.train_step()["loss"]) for _ in range(4)]
    # The batch really is split: each device holds batch_size / n rays.
    batch = train_lib.sharding.global_batch(trainer.mesh, trainer.batches.batch(0))
    assert {s.data.shape[0] for s in batch["rgb"].addressable_shards} == {128 // n}
    results[n] = (losses, _params(trainer))
  (l1, p1), (l8, p8) = results[1], results[8]
  np.testing.assert_allclose(l8, l1, rtol=1e-5)
  assert l1[-1] != l1[0]  # training moved: the comparison is not between two initial states
  flat1, flat8 = jax.tree.leaves(p1), jax.tree.leaves(p8)
  # The 8 devices sum the batch's gradients in another order; Adam divides by the gradient's
  # own size, so where a hash entry's gradient is near zero that rounding moves the entry by
  # up to ~2e-5 in 4 steps (at -O0, the level a 4-step run compiles at). An error in the
  # sharding moves entries by the step size's order (lr 1e-2).
  for a, b in zip(flat1, flat8):
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=5e-5)


def test_batches_are_a_deterministic_function_of_seed_and_step(toy):
  data = data_lib.SceneData(toy, load_test=False)
  whole = data_lib.RayBatches(data, 100)
  n = whole.num_rays
  seen = np.concatenate([whole.indices(s) for s in range(-(-n // 100))])[:n]
  assert sorted(seen.tolist()) == list(range(n))  # one epoch visits each ray once
  # Two hosts, each taking half of every batch, together read the one-host batch.
  halves = [data_lib.RayBatches(data, 100, local=slice(0, 50)), data_lib.RayBatches(data, 100, local=slice(50, 100))]
  for step in (0, 3, 17):
    np.testing.assert_array_equal(np.concatenate([h.indices(step) for h in halves]), whole.indices(step))
  resumed = data_lib.RayBatches(data, 100, state={"seed": 0, "next_step": 5})
  np.testing.assert_array_equal(next(resumed)["rgb"], whole.batch(5)["rgb"])
  other_seed = data_lib.RayBatches(data_lib.SceneData(toy, data_lib.DataConfig(seed=1), load_test=False), 100)
  assert not np.array_equal(other_seed.indices(0), whole.indices(0))


# ------------------------------------------------------------------- gin errors


def test_bad_gin_bindings_give_a_clear_error(toy, tmp_path, capsys):
  with pytest.raises(train_lib.GinConfigError, match="max_stepz"):
    train_lib.parse_gin([], ["TrainConfig.max_stepz = 3"])
  with pytest.raises(train_lib.GinConfigError, match="NoSuchThing"):
    train_lib.parse_gin([], ["NoSuchThing.x = 1"])
  with pytest.raises(train_lib.GinConfigError, match="does not exist"):
    train_lib.parse_gin([str(tmp_path / "missing.gin")], [])
  with pytest.raises(train_lib.GinConfigError, match="bindings"):
    train_lib.parse_gin([], ["TrainConfig.max_steps = = 3"])
  # A known name with a bad value is caught when the configs are built, before any training.
  train_lib.parse_gin([], ["NerfCastConfig.appearance = 'shiny_embedding'"])
  with pytest.raises(train_lib.GinConfigError, match="shiny_embedding"):
    train_lib.configs_from_gin()
  train_lib.parse_gin([], ["TrainConfig.compute_dtype = 'float16'"])
  with pytest.raises(train_lib.GinConfigError, match="float16"):
    train_lib.configs_from_gin()
  rc = train_lib.main(["--scene", str(toy), "--out", str(tmp_path / "run"), "--no_progress",
                       "--gin_bindings", "TrainConfig.batch_sise = 8"])
  assert rc == 2
  err = capsys.readouterr().err
  assert "batch_sise" in err and "error:" in err
  assert not (tmp_path / "run" / "checkpoints").exists()  # nothing half-started


def test_bad_scene_gives_input_error(tmp_path, capsys):
  rc = train_lib.main(["--scene", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--no_progress"])
  assert rc == 2
  assert "scene.json" in capsys.readouterr().err


# ------------------------------------------------------------------- kill -9, SIGTERM and resume



def _train_cmd(scene, out, steps):
  bindings = [f"TrainConfig.max_steps = {steps}", "TrainConfig.batch_size = 1024", "TrainConfig.checkpoint_every = 5",
              "TrainConfig.keep_checkpoints = 3", "TrainConfig.eval_every = 0", "TrainConfig.log_every = 1",
              "TrainConfig.eval_lpips = False", "TrainConfig.eval_at_end = False"]
  return [sys.executable, "-m", "nerfcast.train", "--scene", str(scene), "--out", str(out),
          "--no_progress", "--gin_configs", *GIN_FILES, "--gin_bindings", *bindings]


def _env():
  # The runs compile the same step: the pytest run's persistent compilation cache (the root
  # conftest.py, in os.environ) pays for it once.
  return dict(os.environ, JAX_NUM_CPU_DEVICES="2")


def _finished_steps(run):
  ckpt = Path(run) / "checkpoints"
  return sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit()) if ckpt.exists() else []


def _restore_raw(run, step):
  with ocp.CheckpointManager((Path(run) / "checkpoints").absolute()) as mgr:
    r = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
  return r["state"], r["meta"]


STEPS = 20
RUNNER = str(HERE / "nerfcast_tiny.py")  # the train CLI, batches optionally delayed


@pytest.fixture(scope="module")
def straight(toy, tmp_path_factory):
  """An uninterrupted run of STEPS steps on 2 devices (the reference of the resume tests)."""
  run = tmp_path_factory.mktemp("straight") / "run"
  subprocess.run(_train_cmd(toy, run, STEPS), check=True, env=_env(), capture_output=True, timeout=600)
  return run


def _assert_same_run(straight, resumed, steps):
  state_a, meta_a = _restore_raw(straight, steps)
  state_b, meta_b = _restore_raw(resumed, steps)
  assert meta_a["step"] == meta_b["step"] == steps
  assert meta_a["data"] == meta_b["data"]
  leaves_a, leaves_b = jax.tree.leaves(state_a), jax.tree.leaves(state_b)
  assert len(leaves_a) == len(leaves_b) > 0
  for a, b in zip(leaves_a, leaves_b):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-7)
  # The logged final loss matches too, and the metrics log has one row per eval (no duplicate rows).
  rows_a = list(csv.DictReader(open(Path(straight) / "metrics.csv")))
  rows_b = list(csv.DictReader(open(Path(resumed) / "metrics.csv")))
  assert [r["step"] for r in rows_a] == [r["step"] for r in rows_b] == [str(steps)]
  np.testing.assert_allclose(float(rows_b[-1]["train_loss"]), float(rows_a[-1]["train_loss"]), rtol=1e-6)


@pytest.mark.slow
def test_resume_after_kill_9_continues_identically(toy, straight, tmp_path):
  killed = tmp_path / "killed"
  proc = subprocess.Popen(_train_cmd(toy, killed, STEPS), env=_env(), stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
  deadline = time.time() + 600
  while not _finished_steps(killed) and time.time() < deadline and proc.poll() is None:
    time.sleep(0.01)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  at_kill = _finished_steps(killed)
  assert at_kill and at_kill[-1] < STEPS, f"kill came too late to test resuming (checkpoints {at_kill})"
  subprocess.run(_train_cmd(toy, killed, STEPS), check=True, env=_env(), capture_output=True, timeout=600)
  _assert_same_run(straight, killed, STEPS)


@pytest.mark.slow
def test_sigterm_checkpoints_exits_and_resumes_identically_also_on_fewer_devices(toy, straight,
                                                                                  tmp_path):
  """SIGTERM mid-run: a checkpoint of the step under way, exit 0. Resumed on the same 2
  devices the run ends as the uninterrupted one; resumed on 1 device (its own resume
  path, another mesh) it reads the same batches and ends at the right step, finite."""
  termed = tmp_path / "termed"
  cmd = [sys.executable, RUNNER] + _train_cmd(toy, termed, STEPS)[3:]  # RUNNER in place of -m nerfcast.train
  proc = subprocess.Popen(cmd, env=dict(_env(), NERFCAST_TEST_BATCH_DELAY="0.1"),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  deadline = time.time() + 600
  while not _finished_steps(termed) and time.time() < deadline and proc.poll() is None:
    time.sleep(0.01)
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=300)
  assert proc.returncode == 0, err[-3000:]
  stopped_at = int(re.search(r"SIGTERM: wrote checkpoint at step (\d+)", err).group(1))
  assert 5 <= stopped_at < STEPS
  assert _finished_steps(termed)[-1] == stopped_at  # the step under way, not the last periodic one
  assert json.loads(out.strip().splitlines()[-1]) == {}  # no final eval of a stopped run
  assert not (termed / "metrics.csv").exists()  # no final row either: the run did not end

  other_mesh = tmp_path / "one_device"
  shutil.copytree(termed, other_mesh)
  subprocess.run(_train_cmd(toy, termed, STEPS), check=True, env=_env(), capture_output=True, timeout=600)
  _assert_same_run(straight, termed, STEPS)

  env1 = dict(_env(), JAX_NUM_CPU_DEVICES="1")
  subprocess.run(_train_cmd(toy, other_mesh, STEPS), check=True, env=env1, capture_output=True, timeout=600)
  assert len(json.loads((other_mesh / "run_info.json").read_text())["devices"]) == 1
  state, meta = _restore_raw(other_mesh, STEPS)
  _, meta_straight = _restore_raw(straight, STEPS)
  assert meta["step"] == STEPS and meta["data"] == meta_straight["data"]
  leaves = jax.tree.leaves(state)
  assert leaves and all(np.all(np.isfinite(np.asarray(x))) for x in leaves
                        if np.issubdtype(np.asarray(x).dtype, np.inexact))


# ------------------------------------------------------------------- run outputs


def test_run_writes_config_metrics_and_plot(toy, tmp_path):
  train_lib.parse_gin(GIN_FILES,
                      ["TrainConfig.max_steps = 6", "TrainConfig.batch_size = 64", "TrainConfig.eval_every = 3",
                       "TrainConfig.checkpoint_every = 3", "TrainConfig.eval_lpips = False", "TrainConfig.num_devices = 1"])
  run = tmp_path / "run"
  final = train_lib.train(toy, run, progress=False)
  assert np.isfinite(final["psnr"])
  rows = list(csv.DictReader(open(run / "metrics.csv")))
  assert [int(r["step"]) for r in rows] == [3, 6]
  assert float(rows[1]["train_seconds"]) >= float(rows[0]["train_seconds"]) > 0
  assert (run / "psnr_vs_time.png").stat().st_size > 1000
  config = (run / "config.gin").read_text()
  assert "TrainConfig.max_steps = 6" in config and "DataConfig.color_space" in config
  info = json.loads((run / "run_info.json").read_text())
  # The toy is marked 'standard' but has highlights: a label alone drops no cone casting.
  assert not any("cast_reflections" in s for s in info["skips"])
  assert any("bounded_box" in s for s in info["skips"])       # and has masks
  assert _finished_steps(run) == [3, 6]
