"""Shared fixtures."""
import pathlib

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def repo_root():
  return REPO_ROOT


@pytest.fixture(scope="session")
def shared_dir():
  if not SHARED.exists():
    pytest.skip(f"reference material folder {SHARED} is absent (it lies beside the repo root)")
  return SHARED


@pytest.fixture(autouse=True)
def _no_gin_bindings_left_behind():
  """Clears gin after each test, so no test ends with its own clear. A command's main() run
  in-process (nerfcast.train.main, relight.train.main) parses its gin files into gin's one
  global registry and leaves them, as a process that then exits may; the next test on that
  worker would build its NerfCastConfig() with those bindings as defaults. (CI once failed five
  test_model.py tests after render_cli.main so; that leak, Trainer.from_run's, is closed at its
  source and checked in test_render_cli.py.)"""
  yield
  import gin  # noqa: PLC0415  (a base dependency of every package; imported late to keep collection light)
  with gin.unlock_config():
    gin.clear_config()
