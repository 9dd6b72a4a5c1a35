"""2 processes x 4 CPU devices (jax.distributed on 127.0.0.1) train the same
run as 1 device: same losses and parameters, each host loading its own rows.
The real UNet and VAE at a tiny size, through the train CLI, started by the
launcher's local mesh (python -m launch.tpu --local 2x4 --run)."""
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

import relight_tiny
from launch import tpu
from relight import train

relight_tiny.share_compiled_programs()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return relight_tiny.write_toy_dataset(tmp_path_factory.mktemp("ds"), num_scenes=3, num_train=5, size=16)


# The VAE stage and one denoiser stage (stage transitions are the single-process tests'):
# three programs to compile, on the 1-device mesh (shared with test_train's runs) and on
# the two processes' mesh. (jax_share_binary_between_hosts, process 0 compiling for both,
# hung here: both processes waited.)
RUN = dict(relight_tiny.TINY_RUN, stages=relight_tiny.TINY_RUN["stages"][:1])
STEPS = RUN["vae_stage"]["steps"] + RUN["stages"][0]["steps"]


def test_two_processes_match_one_device(dataset, tmp_path):
  ref = train.train(tmp_path / "one", dataset=dataset, num_devices=1, **RUN)
  out = tmp_path / "multi"
  # Started as a user starts it: the launcher's local mesh (2 trainer processes, 4 devices each).
  proc = subprocess.run([sys.executable, "-m", "launch.tpu", "--local", "2x4", "--out", str(out), "--run",
                         "--timeout", "400", "--",
                         "--gin_bindings", *relight_tiny.gin_bindings(dataset, stages=RUN["stages"])],
                        capture_output=True, text=True, timeout=500)
  logs = "".join(p.read_text()[-3000:] for p in sorted(tpu.local_logs(out).glob("*.log")))
  assert proc.returncode == 0, proc.stderr + logs
  assert json.loads((out / "run.json").read_text())["mesh"] == {"data": 8, "fsdp": 1}  # one mesh over both hosts' 8 devices
  np.testing.assert_allclose(relight_tiny.read_losses(out), relight_tiny.read_losses(tmp_path / "one"),
                             rtol=2e-5)
  got, record = relight_tiny.final_params(out, like=ref["state"])
  assert int(got["step"]) == STEPS and record["stage"] == 1
  relight_tiny.assert_trained_alike(got, jax.device_get(ref["state"]), lr=relight_tiny.TINY_LR, steps=STEPS)
