"""eval.platforms: a CPU machine with libtpu installed starts no TPU backend (and prints none of
libtpu's start-up errors); a TPU chip, or an explicit JAX_PLATFORMS, is left to JAX."""
import importlib.util
import os
import subprocess
import sys

from eval import platforms

CHILD = """
from eval import errors, platforms
import jax
import os, subprocess, sys
def show():
  print("devices", jax.devices()[0].platform)
  # A process this one starts (a spawned run, a launched job) inherits the choice.
  child = subprocess.run([sys.executable, "-c", "import jax; print('child', jax.devices()[0].platform)"],
                         capture_output=True, text=True)
  print(child.stdout.strip())
  sys.stderr.write(child.stderr)
errors.run_cli(show)
"""


def _pci_tree(root, vendors):
  for k, vendor in enumerate(vendors):
    d = root / f"0000:00:{k:02x}.0"
    d.mkdir(parents=True)
    (d / "vendor").write_text(vendor + "\n")
  return root


def test_tpu_chips_are_found_by_their_pci_vendor(tmp_path):
  dev = tmp_path / "dev"
  dev.mkdir()
  assert not platforms.has_tpu_chips(_pci_tree(tmp_path / "cpu", ["0x8086", "0x1af4", "0x10de"]), dev)
  assert platforms.has_tpu_chips(_pci_tree(tmp_path / "tpu", ["0x8086", "0x1ae0"]), dev)
  assert not platforms.has_tpu_chips(tmp_path / "absent", dev)
  (dev / "accel0").touch()  # a TPU VM's device file, whatever the PCI tree says
  assert platforms.has_tpu_chips(tmp_path / "absent", dev)


def _child(env):
  return subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env,
                        timeout=120)


def test_a_command_line_on_a_cpu_box_starts_no_tpu_backend():
  env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
  proc = _child(env)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert "devices cpu" in proc.stdout and "child cpu" in proc.stdout
  if not platforms.has_tpu_chips():
    # Without the rule libtpu (installed under CI) prints its metadata probe's errors here.
    assert "TPU" not in proc.stderr, proc.stderr[-2000:]
  if importlib.util.find_spec("libtpu") is not None and not platforms.has_tpu_chips():
    probe = subprocess.run([sys.executable, "-c", "from eval import platforms; print(platforms.skip_absent_tpu())"],
                           capture_output=True, text=True, env=env, timeout=120)
    assert probe.stdout.split()[-1] in ("cpu", "cuda,cpu"), probe.stdout + probe.stderr


def test_an_explicit_jax_platforms_is_kept():
  probe = subprocess.run([sys.executable, "-c", "from eval import platforms; print(platforms.skip_absent_tpu())"],
                         capture_output=True, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=120)
  assert probe.stdout.split()[-1] == "None", probe.stdout + probe.stderr
