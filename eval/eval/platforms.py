"""Which JAX backends a command line starts.

libtpu (the `tpu` extra, which CI and TPU sizing install on CPU machines too) registers a TPU
backend that JAX tries first when JAX_PLATFORMS is unset. On a machine without TPU chips it then
probes the cloud metadata server and prints a screen of "could not determine TPU accelerator
type" errors before JAX falls back to the CPU. Our command lines call `skip_absent_tpu()` first,
so a user sees only our own output; an explicit JAX_PLATFORMS is always kept, and TPU compiles
for an abstract topology (relight.sizing, launch.tpu) do not need the TPU backend started.
"""
import importlib.util
import os
from pathlib import Path

GOOGLE_PCI_VENDOR = "0x1ae0"  # TPU chips are PCI devices of Google's vendor id
CUDA_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin")


def has_tpu_chips(pci_devices: str | os.PathLike = "/sys/bus/pci/devices",
                  dev: str | os.PathLike = "/dev") -> bool:
  """Whether any PCI device under pci_devices is Google's (a TPU chip), or dev/accel* exists
  (older TPU VMs' device files)."""
  if any(Path(dev).glob("accel*")):
    return True
  root = Path(pci_devices)
  if not root.is_dir():
    return False
  for vendor in root.glob("*/vendor"):
    try:
      if vendor.read_text().strip().lower() == GOOGLE_PCI_VENDOR:
        return True
    except OSError:
      continue
  return False


def platforms_without_tpu() -> str:
  """The JAX_PLATFORMS value that starts every backend but the TPU one: CUDA where its plugin is
  installed (JAX skips it quietly without a visible GPU), then the CPU."""
  cuda = any(importlib.util.find_spec(name) is not None for name in CUDA_PLUGINS)
  return "cuda,cpu" if cuda else "cpu"


def skip_absent_tpu() -> str | None:
  """Leaves the TPU backend out when libtpu is installed, no TPU chip is present and JAX_PLATFORMS
  is unset (and JAX has started no backend yet). -> the platforms set, or None if nothing changed."""
  if os.environ.get("JAX_PLATFORMS") or importlib.util.find_spec("libtpu") is None:
    return None
  if has_tpu_chips():
    return None
  import jax
  from jax._src import xla_bridge  # whether a backend already started (then the choice is made)
  if jax.config.jax_platforms or xla_bridge.backends_are_initialized():
    return None
  platforms = platforms_without_tpu()
  jax.config.update("jax_platforms", platforms)
  # Its subprocesses (a bench's spawned runs, the demo's and a sweep's jobs) start alike.
  os.environ["JAX_PLATFORMS"] = platforms
  return platforms
