"""Atomic writes: a reader sees the old file or the complete new one, never half.

Everything is written to a temporary sibling and moved into place with
os.replace (atomic on POSIX within one filesystem).
"""
import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from eval.errors import InputError


def _umask() -> int:
  mask = os.umask(0)
  os.umask(mask)
  return mask


@contextlib.contextmanager
def atomic_path(path):
  """Yields a temporary path beside `path`; renames it onto `path` on success.

  On any exception the temporary file is removed and `path` is untouched.
  The temporary name keeps the suffix so writers that dispatch on it work.
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(
      prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
  os.close(fd)
  # mkstemp makes the file owner-only (0600); outputs get the usual umask mode instead.
  os.chmod(tmp, 0o666 & ~_umask())
  try:
    yield Path(tmp)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


def atomic_write_bytes(path, data: bytes) -> None:
  with atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())


def atomic_write_text(path, text: str) -> None:
  atomic_write_bytes(path, text.encode("utf-8"))


def _check_parents(path: Path) -> None:
  for parent in path.parents:
    if parent.exists():
      if not parent.is_dir():
        raise InputError(parent, f"is a file, so {path} cannot be created under it")
      if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(parent, f"folder is not writable, so {path} cannot be created")
      return


def check_output_file(path) -> None:
  """Refuses an output file path that is a folder or lies under a file; call before the work."""
  path = Path(path)
  if path.is_dir():
    raise InputError(path, "output path is a folder; give a file name")
  _check_parents(path)


def check_output_dir(path, marker, overwrite: bool = False, *, overwrite_does: str = "replace it") -> None:
  """Refuses an output folder we may not replace; call before any expensive work.

  `path` may be used when it does not exist, is an empty folder, is an output of
  the same command (holds `marker`, or one of several markers: a name that command
  writes, last for a finished output or first for a resumable one), or when
  overwrite is set. Anything else (a folder of someone else's files, an
  unfinished one, a regular file) raises InputError naming it: we never delete
  or write over what we did not write. overwrite_does: what --overwrite would do.
  """
  path = Path(path)
  markers = (marker,) if isinstance(marker, str) else tuple(marker)
  if not os.path.lexists(path):
    _check_parents(path)
    return
  if not path.is_dir() or path.is_symlink():
    raise InputError(path, "output path exists and is not a folder; choose another --out")
  if overwrite or any(os.path.lexists(path / m) for m in markers) or not any(path.iterdir()):
    return
  # A marker being written by another process of the same command (a dataset shard on
  # another host): atomic_path's temporary name for it.
  writing = [(f".{Path(m).stem}.", f".tmp{Path(m).suffix}") for m in markers]
  if any(p.name.startswith(a) and p.name.endswith(b) for p in path.iterdir() for a, b in writing):
    return
  raise InputError(path, f"output folder exists and is not an output of this command "
                         f"(no {' or '.join(markers)}); choose another --out, or pass --overwrite to "
                         f"{overwrite_does}")


def claim_output_dir(path, marker, overwrite: bool = False, marker_data: dict | None = None, *,
                     overwrite_does: str = "write into it", checked: bool = False) -> Path:
  """For outputs written into place over time (a run, a dataset, a pipeline): refuses
  `path` as check_output_dir does, then makes it and writes `marker` (the first of
  several) into it at once, so that a rerun recognises the folder as its own (resumes).
  checked: the caller ran check_output_dir already (several processes: all check, then one claims)."""
  path = Path(path)
  markers = (marker,) if isinstance(marker, str) else tuple(marker)
  if not checked:
    check_output_dir(path, markers, overwrite, overwrite_does=overwrite_does)
  path.mkdir(parents=True, exist_ok=True)
  if not os.path.lexists(path / markers[0]):
    atomic_write_text(path / markers[0], json.dumps(marker_data or {}, indent=1, sort_keys=True))
  return path


@contextlib.contextmanager
def atomic_dir(path, marker: str, marker_data: dict | None = None, *, overwrite: bool = False):
  """Yields a temporary folder beside `path`; renames it onto `path` on success.

  Used for outputs made of many files (a results folder, a scene) that must
  appear complete or not at all. `marker` (JSON of `marker_data`) is written
  last inside the folder: it marks a finished output of this command, which a
  rerun may replace; any other existing `path` is refused (check_output_dir)
  unless overwrite is set.
  """
  path = Path(path)
  check_output_dir(path, marker, overwrite)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
  os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it owner-only; outputs get the umask mode
  try:
    yield tmp
    atomic_write_text(tmp / marker, json.dumps(marker_data or {}, indent=1, sort_keys=True))
    check_output_dir(path, marker, overwrite)  # appeared while we worked?
    if path.exists():
      old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
      os.replace(path, old / path.name)
      os.replace(tmp, path)
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.replace(tmp, path)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
