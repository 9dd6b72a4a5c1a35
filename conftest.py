"""Root pytest configuration.

* Puts this checkout's members first on sys.path, so tests always exercise the
  tree they live in (also from a git worktree that shares a venv).
* Gives jax an 8-device CPU platform (sharding tests build meshes on it); this
  must happen before jax initialises, hence here and not in a fixture.
"""
import os
import sys

_ROOT = os.path.dirname(os.path.abspath(__file__))
for _member in ("launch", "datagen", "relight", "nerfcast", "eval"):
  sys.path.insert(0, os.path.join(_ROOT, _member))

# Test helper modules (tests/<stage>/*_reference.py etc.) import by bare name; the
# importlib import mode does not put test folders on sys.path, so we do.
for _tests in sorted(os.listdir(os.path.join(_ROOT, "tests"))):
  _dir = os.path.join(_ROOT, "tests", _tests)
  if os.path.isdir(_dir) and not _tests.startswith(("_", ".")):
    sys.path.append(_dir)

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests that shell out to the CLIs get the same view of the tree.
os.environ["PYTHONPATH"] = os.pathsep.join(
    [os.path.join(_ROOT, m) for m in ("eval", "nerfcast", "relight", "datagen", "launch")]
    + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
