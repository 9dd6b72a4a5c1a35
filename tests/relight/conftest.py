"""The relight trainer tests' one shared run (relight_tiny.TINY_RUN on one device).

test_train, test_checkpoint and test_multihost each compare against it and test_cli exports it;
they carry the same xdist group (relight_tiny.SHARED_RUN_GROUP), so one worker runs all four and
the run is made once.
"""
import shutil
import types

import jax
import pytest

import relight_tiny

@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
  return relight_tiny.write_toy_dataset(tmp_path_factory.mktemp("ds"), num_scenes=3, num_train=5, size=16)


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset, tmp_path_factory):
  """TINY_RUN on one device, stopped at the end of denoiser stage 1 (STAGE1_END; that folder
  kept as a copy, and its state), then resumed there to the end.

  Returns a namespace: stage1_dir, stage1_state (numpy), dir, result (train.train's).
  """
  from relight import train
  out = tmp_path_factory.mktemp("tiny_run") / "run"
  first = train.train(out, dataset=tiny_dataset, num_devices=1, stop_at_step=relight_tiny.STAGE1_END,
                      **relight_tiny.TINY_RUN)
  stage1_dir = tmp_path_factory.mktemp("tiny_run_stage1") / "run"
  shutil.copytree(out, stage1_dir)
  result = train.train(out, dataset=tiny_dataset, num_devices=1, **relight_tiny.TINY_RUN)
  assert first["step"] == relight_tiny.STAGE1_END and result["step"] == relight_tiny.TOTAL_STEPS
  return types.SimpleNamespace(stage1_dir=stage1_dir, stage1_state=jax.device_get(first["state"]), dir=out,
                               result=result)
