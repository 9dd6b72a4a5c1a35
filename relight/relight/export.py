"""The inference export's file format: a record (EXPORT_FILE, written last) and flat weights.

An export folder holds `relight_export.json` (the model configs, image size, latent scale,
conditioning choices, the sampler settings it was validated with) and `params.npz`, whose keys
are "unet/<path>" and "vae/<path>" ('/'-joined parameter paths of the NNX modules' pure dicts),
float16 on disk. `relight.cli` writes and serves exports; `relight.train` fine-tunes one
(train.init_from).
"""
from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.errors import InputError
from relight import unet as unet_lib
from relight import vae as vae_lib

EXPORT_FILE = "relight_export.json"
PARAMS_FILE = "params.npz"
MODELS = ("unet", "vae")


def path_key(path) -> str:
  """'/'-joined path; list indices and their string form (after orbax) read alike."""
  return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def flat(tree) -> dict:
  """{"/<path>": numpy array} of a pytree."""
  return {"/" + path_key(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def unflat(template, flat_params: dict, where):
  """`template`'s tree with its leaves read from `flat_params` (cast to the template's dtypes);
  a missing or mis-shaped parameter is an InputError naming `where`."""
  leaves = []
  for p, x in jax.tree_util.tree_flatten_with_path(template)[0]:
    key = "/" + path_key(p)
    if key not in flat_params or flat_params[key].shape != x.shape:
      raise InputError(where, f"checkpoint lacks or mis-shapes parameter {key}")
    leaves.append(jnp.asarray(flat_params[key], x.dtype))
  return jax.tree.unflatten(jax.tree.structure(template), leaves)


def _config(cls, d: dict):
  # Every field is passed: a field the record lacks takes the class's own default, not what an
  # active gin config binds (a run's gin must not rewrite the model an older record describes).
  fields = dataclasses.fields(cls)
  values = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
  values.update({k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in {f.name for f in fields}})
  return cls(**values)


def model_configs(record: dict, where) -> tuple:
  """(UNetConfig, VAEConfig) a record describes (an export's, or a training run's): fields this
  version lacks are ignored, fields the record lacks take their defaults; a bad entry is an
  InputError naming `where`."""
  try:
    return _config(unet_lib.UNetConfig, record["unet_config"]), _config(vae_lib.VAEConfig, record["vae_config"])
  except (KeyError, TypeError, ValueError, AttributeError) as e:
    raise InputError(where, f"bad model config in the record ({type(e).__name__}: {e})") from None


def is_export(folder) -> bool:
  return (Path(folder) / EXPORT_FILE).exists()


def read(folder: Path) -> tuple[dict, dict]:
  """(record, {"unet": flat params, "vae": flat params}) of an export folder; a damaged file is
  an InputError naming it."""
  folder = Path(folder)
  record_path, params_path = folder / EXPORT_FILE, folder / PARAMS_FILE
  try:
    record = json.loads(record_path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise InputError(record_path, f"cannot read the export record ({type(e).__name__}: {e})") from None
  if not isinstance(record, dict) or not {"unet_config", "vae_config", "image_size"} <= set(record):
    raise InputError(record_path, "not an export record (needs unet_config, vae_config, image_size)")
  try:
    with np.load(params_path) as npz:
      arrays = {k: npz[k] for k in npz.files}
  except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
    raise InputError(params_path, f"cannot read the exported parameters ({type(e).__name__}: {e})") from None
  return record, {m: {k[len(m):]: v for k, v in arrays.items() if k.startswith(m + "/")} for m in MODELS}


def write_params(path: Path, params: dict) -> None:
  """params.npz of {"unet": tree, "vae": tree}: float32 leaves stored as float16, which halves
  the export (the CPU model: 29 -> 15 MB); readers cast back to the modules' float32, and
  inference does not see the 1e-3 relative rounding."""
  half = lambda tree: {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in flat(tree).items()}
  np.savez(path, **{f"{m}{k}": v for m in MODELS for k, v in half(params[m]).items()})
