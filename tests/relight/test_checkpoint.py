"""Checkpoints of a real run (the real UNet and VAE, tiny): SIGTERM writes a checkpoint
(with the data-iterator state) and exits; the run resumes on a mesh of fewer devices
(its own resume path, re-laid out on the smaller mesh), survives a kill -9 there, and
resumed again trains as the uninterrupted run did."""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import relight_tiny

# One worker runs this module with test_train and test_multihost (conftest.tiny_run).
pytestmark = pytest.mark.xdist_group(relight_tiny.SHARED_RUN_GROUP)
RUNNER = str(Path(relight_tiny.__file__))  # the train CLI, batches optionally delayed
TOTAL = relight_tiny.TOTAL_STEPS  # VAE 2, then 5 steps of N = 2, then 5 of N = 4


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
  return tiny_dataset


def launch(out, dataset, delay="0", run=None):
  """The train CLI on `run` in a subprocess."""
  cmd = [sys.executable, RUNNER, "--out", str(out), "--gin_bindings",
         *relight_tiny.gin_bindings(dataset, **(run or {}))]
  env = dict(os.environ, RELIGHT_TEST_BATCH_DELAY=delay)
  return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_rows(proc, out, rows, timeout=240):
  deadline = time.time() + timeout
  while time.time() < deadline:
    csv = Path(out) / "loss.csv"
    if csv.exists() and len(csv.read_text().splitlines()) - 1 >= rows:
      return
    if proc.poll() is not None:
      raise AssertionError(f"run ended early (rc {proc.returncode}): {proc.stderr.read()[-2000:]}")
    time.sleep(0.02)
  proc.kill()
  raise AssertionError("run made no progress")


def test_sigterm_checkpoints_then_kill9_and_resume_on_another_device_count(dataset, tiny_run, tmp_path):
  """SIGTERM on a 2-device mesh: a checkpoint with the data-iterator state, exit 0. The same
  folder resumed by the train CLI on a 1-device mesh (its own resume path, re-laid out on the
  smaller mesh) is killed with kill -9 mid-way; resumed once more, it trains to the last step as
  the shared 1-device run (conftest.tiny_run, never signalled) did.

  The processes have the test's device count (8), so the 1-device programs are the shared run's,
  read from the run's persistent compilation cache instead of compiled again: a process's device
  count is part of a cache entry's key."""
  out = tmp_path / "term"
  proc = launch(out, dataset, delay="0.15", run=dict(num_devices=2))
  wait_for_rows(proc, out, 5)
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=120)
  assert proc.returncode == 0, err[-3000:]
  step = int(re.search(r"SIGTERM: wrote checkpoint at step (\d+)", err).group(1))
  assert 5 <= step < TOTAL - 4
  summary = json.loads((out / "run.json").read_text())
  assert summary["stopped"] == "SIGTERM" and summary["mesh"] == {"data": 2, "fsdp": 1}
  state, record = relight_tiny.final_params(out)
  assert int(state["step"]) == step
  # One batch of 8 per step over 3 scenes: the iterator is at sample 8 * step.
  assert (record["data"]["epoch"], record["data"]["position"]) == divmod(8 * step, 3)
  assert record["stage"] == (0 if step <= 2 else 1)

  # Resumed on 1 device, then kill -9: no exit path runs, nothing is written at the kill.
  proc = launch(out, dataset, delay="0.15", run=dict(num_devices=1))
  wait_for_rows(proc, out, step + 3)
  proc.send_signal(signal.SIGKILL)
  _, err = proc.communicate(timeout=60)
  assert proc.returncode == -signal.SIGKILL
  assert f"resumed from step {step} (stage {record['stage']}) on a mesh of {{'data': 1, 'fsdp': 1}}" in err
  killed_at = len((out / "loss.csv").read_text().splitlines()) - 1
  assert step + 3 <= killed_at < TOTAL
  assert json.loads((out / "run.json").read_text())["stopped"] == "SIGTERM"  # still the first run's

  proc = launch(out, dataset, run=dict(num_devices=1))
  _, err = proc.communicate(timeout=300)
  assert proc.returncode == 0, err[-3000:]
  resumed_from = int(re.search(r"resumed from step (\d+)", err).group(1))
  assert step <= resumed_from <= killed_at
  summary = json.loads((out / "run.json").read_text())
  assert summary["stopped"] is None and summary["step"] == TOTAL and summary["mesh"] == {"data": 1, "fsdp": 1}
  state, record = relight_tiny.final_params(out)
  assert int(state["step"]) == TOTAL and record["stage"] == 2
  assert [s for s, _ in relight_tiny.read_losses(out)] == list(range(1, TOTAL + 1))  # each step once
  leaves = [np.asarray(x) for x in jax.tree.leaves(state)]
  assert all(np.all(np.isfinite(x)) for x in leaves if np.issubdtype(x.dtype, np.inexact))
  reference, ref = tiny_run.dir, tiny_run.result  # never signalled, 1 device: same losses and training
  np.testing.assert_allclose(relight_tiny.read_losses(out), relight_tiny.read_losses(reference), rtol=2e-5)
  got, _ = relight_tiny.final_params(out, like=ref["state"])
  relight_tiny.assert_trained_alike(got, jax.device_get(ref["state"]), lr=relight_tiny.TINY_LR, steps=TOTAL)
