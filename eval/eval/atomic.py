"""Atomic writes: a reader sees the old file or the complete new one, never half.

Everything is written to a temporary sibling and moved into place with
os.replace (atomic on POSIX within one filesystem).
"""
import contextlib
import os
import shutil
import tempfile
from pathlib import Path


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


@contextlib.contextmanager
def atomic_dir(path):
  """Yields a temporary folder beside `path`; renames it onto `path` on success.

  An existing `path` is replaced whole. Used for outputs made of many files
  (a results folder, a scene) that must appear complete or not at all.
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
  try:
    yield tmp
    if path.exists():
      old = path.with_name(f".{path.name}.old")
      shutil.rmtree(old, ignore_errors=True)
      os.replace(path, old)
      os.replace(tmp, path)
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.replace(tmp, path)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
