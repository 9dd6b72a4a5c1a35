"""Root pytest configuration.

* Puts this checkout's members first on sys.path, so tests always exercise the
  tree they live in (also from a git worktree that shares a venv).
* Gives jax an 8-device CPU platform (sharding tests build meshes on it); this
  must happen before jax initialises, hence here and not in a fixture.
* Gives the run one persistent compilation cache (_share_compiled_programs).
"""
import importlib.util
import os
import shutil
import sys
import tempfile

_ROOT = os.path.dirname(os.path.abspath(__file__))
# The members: the one list, pyproject.toml's [tool.uv.workspace], read by
# scripts/members.py (as scripts/env.sh and scripts/setup.sh do), in its order on the path.
_spec = importlib.util.spec_from_file_location("_members", os.path.join(_ROOT, "scripts", "members.py"))
_members = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_members)
_MEMBER_PATHS = [os.path.join(_ROOT, m) for m in _members.members(_ROOT)]
sys.path[:0] = _MEMBER_PATHS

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
    _MEMBER_PATHS + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))


def _share_compiled_programs():
  """One persistent JAX compilation cache for this pytest run, set in the process that loads
  this file first (xdist's controller, before it starts the workers), so the workers and every
  process a test starts inherit it. Tests build the same tiny models many times, and each
  nerfcast Trainer jits its own step (a new function: jax's in-memory cache never hits); with
  the cache a run compiles each program once. It starts empty (a clean clone compiles
  everything once) and is removed at the end of the run; a JAX_COMPILATION_CACHE_DIR set by
  the caller is used as is. Returns the folder made here, or None."""
  # Every program, however quick to compile (a caller's own values stand).
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
  if "JAX_COMPILATION_CACHE_DIR" in os.environ:
    return None
  path = tempfile.mkdtemp(prefix="pytest-jax-cache-")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = path
  if "jax" in sys.modules:  # imported before this file (by a plugin): it read the environment already
    import jax
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                      int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))
  return path


_COMPILATION_CACHE_MADE_HERE = _share_compiled_programs()


def pytest_sessionfinish(session):
  if _COMPILATION_CACHE_MADE_HERE and not hasattr(session.config, "workerinput"):  # xdist's controller
    shutil.rmtree(_COMPILATION_CACHE_MADE_HERE, ignore_errors=True)
