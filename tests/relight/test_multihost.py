"""2 processes x 4 CPU devices (jax.distributed on 127.0.0.1) train the same
run as 1 device: same losses and parameters, each host loading its own rows.
The real UNet and VAE at a tiny size, through the train CLI, started by the
launcher's local mesh (python -m launch.tpu --local 2x4 --run)."""
import json
import subprocess
import sys

import numpy as np
import pytest

import relight_tiny
from launch import tpu

# One worker runs this module with test_train and test_checkpoint (conftest.tiny_run).
pytestmark = pytest.mark.xdist_group(relight_tiny.SHARED_RUN_GROUP)

# The VAE stage and denoiser stage 1 (stage transitions are the single-process tests'):
# two programs to compile on the two processes' mesh, compared with the shared 1-device
# run (conftest.tiny_run) where it stopped, at the end of that stage.
# (jax_share_binary_between_hosts, process 0 compiling for both, hung here: both processes waited.)
STAGES = relight_tiny.TINY_RUN["stages"][:1]
STEPS = relight_tiny.STAGE1_END


def test_two_processes_match_one_device(tiny_dataset, tiny_run, tmp_path):
  dataset = tiny_dataset
  out = tmp_path / "multi"
  # Started as a user starts it: the launcher's local mesh (2 trainer processes, 4 devices each).
  proc = subprocess.run([sys.executable, "-m", "launch.tpu", "--local", "2x4", "--out", str(out), "--run",
                         "--timeout", "400", "--",
                         "--gin_bindings", *relight_tiny.gin_bindings(dataset, stages=STAGES)],
                        capture_output=True, text=True, timeout=500)
  logs = "".join(p.read_text()[-3000:] for p in sorted(tpu.local_logs(out).glob("*.log")))
  assert proc.returncode == 0, proc.stderr + logs
  assert json.loads((out / "run.json").read_text())["mesh"] == {"data": 8, "fsdp": 1}  # one mesh over both hosts' 8 devices
  np.testing.assert_allclose(relight_tiny.read_losses(out), relight_tiny.read_losses(tiny_run.dir)[:STEPS],
                             rtol=2e-5)
  got, record = relight_tiny.final_params(out, like=tiny_run.stage1_state)
  assert int(got["step"]) == STEPS and record["stage"] == 1
  relight_tiny.assert_trained_alike(got, tiny_run.stage1_state, lr=relight_tiny.TINY_LR, steps=STEPS)
