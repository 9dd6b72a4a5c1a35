"""The TPU-compiler tests' gate: libtpu is optional (requirements/tpu.txt, the `tpu` extra)."""
import os

import pytest


def require_libtpu():
  """Skips (with the reason) where libtpu is absent; under CI its absence is a failure."""
  try:
    import libtpu  # noqa: F401
  except ImportError:
    message = "libtpu is not installed (pip install -r requirements/tpu.txt): TPU-compiler sizing unchecked"
    if os.environ.get("CI"):
      pytest.fail(f"{message}; CI installs it (scripts/setup.sh with CI set)")
    pytest.skip(message)
