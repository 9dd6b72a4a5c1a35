"""A SIGTERM flag for training loops: the handler only records the request; the
loop checks `agreed()` between steps, writes a checkpoint and returns cleanly.

Every trainer (relight.train, nerfcast.train) uses this one, so both stop the
same way: a pre-empted job's SIGTERM becomes a checkpoint and exit 0, and the
next start resumes from it.
"""
import signal

import numpy as np


class StopFlag:
  """Set by SIGTERM between install() and uninstall() (also a context manager)."""

  def __init__(self):
    self.requested = False
    self._previous = None

  def install(self):
    self._previous = signal.signal(signal.SIGTERM, self._handle)
    return self

  def _handle(self, signum, frame):
    self.requested = True

  def uninstall(self):
    if self._previous is not None:
      signal.signal(signal.SIGTERM, self._previous)
      self._previous = None

  def __enter__(self):
    return self.install()

  def __exit__(self, *exc):
    self.uninstall()

  def agreed(self) -> bool:
    """True on every process if any process was asked to stop (a collective when
    there are several jax processes: call it at the same step on all of them)."""
    import jax
    if jax.process_count() == 1:
      return self.requested
    from jax.experimental import multihost_utils
    flags = multihost_utils.process_allgather(np.array([self.requested], np.int32))
    return bool(np.any(flags))
