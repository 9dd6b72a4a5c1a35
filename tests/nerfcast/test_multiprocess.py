"""2 processes x 4 CPU devices (jax.distributed on 127.0.0.1) run `nerfcast.train` and
match a 1-device run of the same config: same parameters, same logged loss, and the
end-of-run test-view evaluation works on a mesh that spans both processes."""
import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from eval.toy_scene import write_toy_scene
from nerfcast import train as train_lib

ROOT = Path(__file__).resolve().parents[2]
GIN_FILES = [str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin")]
STEPS = 4
BINDINGS = [f"TrainConfig.max_steps = {STEPS}", "TrainConfig.batch_size = 128", f"TrainConfig.checkpoint_every = {STEPS}",
            "TrainConfig.eval_every = 0", "TrainConfig.log_every = 1", "TrainConfig.eval_lpips = False",
            "TrainConfig.lr_warmup_steps = 1"]


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def restore_raw(run, like=None):
  """A run's step-STEPS checkpoint on this process's first device (`like`: a tree giving the
  structure, needed for a checkpoint written by processes with other devices)."""
  target = None
  if like is not None:
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), like)
  with ocp.CheckpointManager((Path(run) / "checkpoints").absolute()) as mgr:
    r = mgr.restore(STEPS, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                   meta=ocp.args.JsonRestore()))
  return r["state"], r["meta"]


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_match_one_device(tmp_path):
  scene = tmp_path / "scene"
  write_toy_scene(scene, num_train=4, num_test=2, size=16)
  one = tmp_path / "one"
  train_lib.parse_gin(GIN_FILES, [*BINDINGS, "TrainConfig.num_devices = 1"])
  try:
    ref_metrics = train_lib.train(scene, one, progress=False)
  finally:
    train_lib.parse_gin([], [])

  multi = tmp_path / "multi"
  port = free_port()
  env = dict(os.environ, JAX_NUM_CPU_DEVICES="4", JAX_PLATFORMS="cpu")
  procs = [subprocess.Popen(
      [sys.executable, "-m", "nerfcast.train", "--scene", str(scene), "--out", str(multi), "--no_progress",
       "--coordinator", f"127.0.0.1:{port}", "--num_processes", "2", "--process_id", str(i),
       "--gin_configs", *GIN_FILES, "--gin_bindings", *BINDINGS],
      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
  outs = [p.communicate(timeout=500) for p in procs]
  for p, (_, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]

  info = json.loads((multi / "run_info.json").read_text())
  assert info["processes"] == 2 and len(info["devices"]) == 8  # one mesh over both hosts' devices
  state_1, meta_1 = restore_raw(one)
  state_m, meta_m = restore_raw(multi, like=state_1)
  assert meta_1["step"] == meta_m["step"] == STEPS and meta_1["data"] == meta_m["data"]
  leaves_1, leaves_m = jax.tree.leaves(state_1), jax.tree.leaves(state_m)
  assert len(leaves_1) == len(leaves_m) > 0
  # atol as test_train.py::test_one_device_and_eight_device_mesh_agree (the 8 devices' other
  # summation order, through Adam, at the -O0 a 4-step run compiles at).
  for a, b in zip(leaves_1, leaves_m):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=5e-5)
  row_1 = list(csv.DictReader(open(one / "metrics.csv")))[-1]
  row_m = list(csv.DictReader(open(multi / "metrics.csv")))[-1]
  np.testing.assert_allclose(float(row_m["train_loss"]), float(row_1["train_loss"]), rtol=1e-5)
  # The final test-view evaluation ran across processes and agrees with the 1-device run.
  final = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
  assert final[0] == final[1]
  np.testing.assert_allclose(final[0]["psnr"], ref_metrics["psnr"], rtol=1e-4)
