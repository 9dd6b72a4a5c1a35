"""Resumable pipeline steps: each runs once, records completion, and is skipped on rerun.

A step is a command (a list of argv) or a Python callable. Its completion marker
`<run>/.steps/<name>.done` is written (atomically) only after it succeeded, so a
killed pipeline resumes at the first unfinished step. Each step's output goes to
`<run>/logs/<name>.log`.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from eval.atomic import atomic_write_text


class StepFailed(RuntimeError):
  """A step's command exited non-zero; `code` is its exit status (2: bad input, see eval.errors)."""

  def __init__(self, message: str, code: int | None = None):
    super().__init__(message)
    self.code = code


def die_with_parent() -> None:
  """SIGKILLs the calling process when the process that started it dies (Linux; elsewhere
  nothing). Run in a child: before exec (run_step's preexec_fn) or first thing in a worker.

  A sweep worker killed with kill -9 must not leave its training subprocess running
  (and writing into the job folder) behind it: a rerun would then race it.
  """
  import ctypes
  import signal
  PR_SET_PDEATHSIG = 1
  with contextlib.suppress(OSError, AttributeError):
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def python_module(module: str, *args) -> list[str]:
  """argv running `python -m module args` with this interpreter."""
  return [sys.executable, "-m", module, *map(str, args)]


def run_step(run_dir: Path, name: str, action: Sequence[str] | Callable[[], object], *,
             outputs: Sequence[Path] = (), env: dict | None = None, cwd: Path | None = None) -> bool:
  """Runs a step unless its marker exists and its outputs are present.

  Returns True if the step ran now, False if it was already complete.
  """
  marker = run_dir / ".steps" / f"{name}.done"
  log = run_dir / "logs" / f"{name}.log"
  if marker.exists() and all(Path(p).exists() for p in outputs):
    print(f"[{name}] already done (remove {marker} to redo)")
    return False
  log.parent.mkdir(parents=True, exist_ok=True)
  start = time.time()
  print(f"[{name}] running ... (log: {log})", flush=True)
  if callable(action):
    action()
  else:
    with open(log, "w") as f:
      f.write("$ " + " ".join(map(str, action)) + "\n")
      f.flush()
      proc = subprocess.Popen(list(map(str, action)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              env={**os.environ, **(env or {})}, text=True, bufsize=1, cwd=cwd,
                              preexec_fn=die_with_parent if sys.platform == "linux" else None)
      for line in proc.stdout:
        f.write(line)
        # Progress bars redraw with \r; show the step's own summary lines only.
        if line.startswith(("[", "wrote", "skip", "Skip", "PSNR", "|", "step")):
          print(f"  {line.rstrip()}", flush=True)
      code = proc.wait()
    if code != 0:
      tail = "".join(open(log).readlines()[-25:])
      raise StepFailed(f"step {name!r} failed with exit code {code}; last lines of {log}:\n{tail}", code)
  seconds = time.time() - start
  atomic_write_text(marker, json.dumps({"seconds": seconds, "finished": time.time()}))
  print(f"[{name}] done in {seconds:.1f} s", flush=True)
  return True
