"""The one place that imports Mitsuba and picks its variant.

Order of preference: an explicit `variant` argument, else the `DATAGEN_VARIANT`
environment variable, else `cuda_ad_rgb` where a GPU is visible, else
`llvm_ad_rgb`, else `scalar_rgb` (with a warning: it is ~10-50x slower).

drjit's LLVM backend needs `DRJIT_LIBLLVM_PATH` to point at a libLLVM; we set
the Debian path by default (before the first mitsuba import) so a plain
`python -m datagen.cli` works on the set-up machine.
"""
from __future__ import annotations

import os
import shutil
import warnings

DEFAULT_LIBLLVM = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"
FALLBACK_VARIANT = "scalar_rgb"

_state: dict = {}


def _preferred_variants() -> list[str]:
  order = []
  if os.environ.get("CUDA_VISIBLE_DEVICES", "0") != "" and shutil.which("nvidia-smi"):
    order.append("cuda_ad_rgb")
  order += ["llvm_ad_rgb", FALLBACK_VARIANT]
  return order


def mitsuba(variant: str | None = None):
  """Returns the mitsuba module with a variant set (set once per process).

  A requested variant that fails to initialise falls back to `scalar_rgb`
  with a warning. Asking for a different variant than the one already set
  switches it (objects of the old variant must not be mixed in).
  """
  os.environ.setdefault("DRJIT_LIBLLVM_PATH", DEFAULT_LIBLLVM)
  import mitsuba as mi  # noqa: PLC0415  (mitsuba is imported only here)
  requested = variant or os.environ.get("DATAGEN_VARIANT") or None
  if "variant" in _state and (requested is None or requested == _state["variant"]):
    return mi
  candidates = [requested] if requested else _preferred_variants()
  if FALLBACK_VARIANT not in candidates:
    candidates.append(FALLBACK_VARIANT)
  errors = []
  for name in candidates:
    try:
      mi.set_variant(name)
      if name != FALLBACK_VARIANT:
        # set_variant succeeds lazily; a broken libLLVM/CUDA shows on first use.
        import drjit as dr  # noqa: PLC0415
        dr.eval(mi.Float([1.0]) + 1.0)
    except Exception as e:  # noqa: BLE001  (any init failure means: try the next one)
      errors.append(f"{name}: {type(e).__name__}: {e}")
      continue
    if errors or (name == FALLBACK_VARIANT and requested != FALLBACK_VARIANT):
      warnings.warn(f"datagen: using mitsuba variant {name!r} (slow) because "
                    + ("; ".join(errors) if errors else "no faster variant is available"), RuntimeWarning, stacklevel=2)
    _state["variant"] = name
    return mi
  raise RuntimeError("datagen: no mitsuba variant could be initialised: " + "; ".join(errors))


def variant() -> str:
  """The variant in use (initialising the default one if needed)."""
  mitsuba()
  return _state["variant"]
