"""Orbax checkpoints of a training run: arrays (params, optimizer state, EMA,
step) plus a JSON record (stage index, data-iterator state, latent scale, ...).

Saves are asynchronous (the train loop goes on while arrays are written) and
atomic: orbax writes into a temporary folder and renames it when complete, so
a run killed mid-save (kill -9) restores from the previous complete step.
Restoring takes an abstract target whose leaves carry the *current* mesh's
shardings, so a checkpoint written on 8 devices restores onto 4 (or 1).

Small arrays are saved packed. Orbax writes every array as a tensorstore array of its
own, about 3 ms apiece on 2 cores whatever its size, and these train states are mostly
small arrays (biases, norm scales, their Adam moments and EMA): cpu64's state has 1,847
arrays, 1,735 of them of at most 2^16 elements; saved one by one they took 2.61 s to save
and 2.01 s to restore, packed 0.44 s and 0.35 s (`bench/bench_relight_checkpoint.py`;
`docs/relight_train.md`, "Checkpoints"). Fully replicated arrays of at most
PACK_MAX_ELEMENTS elements are concatenated into one array per dtype (item "packed"); the
others are saved one by one (item "state"); item "layout" (JSON) lists every leaf's path,
shape, dtype and place. Checkpoints written before packing (a "state" item holding the
whole tree, no "layout") still restore.
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

# Arrays of at most this many elements (and fully replicated) are packed. Larger ones gain
# nothing from it (their write time is their bytes) and may be sharded.
PACK_MAX_ELEMENTS = 1 << 16
LAYOUT_VERSION = 1


def abstract_like(tree, shardings):
  """ShapeDtypeStructs of `tree` (arrays or ShapeDtypeStructs) placed by `shardings`."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _path_json(path) -> list:
  """A key path as JSON: {"k": dict key}, {"i": sequence index} or {"a": attribute}."""
  out = []
  for key in path:
    if isinstance(key, jax.tree_util.DictKey):
      out.append({"k": key.key})
    elif isinstance(key, jax.tree_util.SequenceKey):
      out.append({"i": key.idx})
    elif isinstance(key, jax.tree_util.GetAttrKey):
      out.append({"a": key.name})
    else:
      raise TypeError(f"checkpoint: unsupported key {key!r} in a state path")
  return out


def _replicated(sharding):
  """A sharding that replicates an array of any rank over `sharding`'s devices."""
  if isinstance(sharding, jax.sharding.NamedSharding):
    return jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
  if isinstance(sharding, jax.sharding.SingleDeviceSharding):
    return sharding
  raise TypeError(f"checkpoint: cannot replicate over a {type(sharding).__name__}")


def _packable(x) -> bool:
  return x.size <= PACK_MAX_ELEMENTS and x.sharding.is_fully_replicated


def _local_copy(x) -> np.ndarray:
  """This process's copy of a fully replicated array (also when other hosts hold the rest)."""
  return np.asarray(x.addressable_data(0))


def _from_host(value: np.ndarray, sharding):
  return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def _leaf_entry(path, x) -> dict:
  """What names a leaf in the layout (and must match a restore target's): path, shape, dtype."""
  return {"path": _path_json(path), "shape": list(x.shape), "dtype": np.dtype(x.dtype).name}


def pack(state):
  """(arrays, packed, layout) of a state whose leaves are jax Arrays: the unpacked arrays
  by name, one 1-D array per dtype of the packed ones (replicated like them), and the layout."""
  flat = jax.tree_util.tree_flatten_with_path(state)[0]
  arrays, parts, ends, leaves, replicate = {}, {}, {}, [], None
  for i, (path, x) in enumerate(flat):
    entry = _leaf_entry(path, x)
    if _packable(x):
      name = entry["packed"] = entry["dtype"]
      entry["offset"] = ends.get(name, 0)
      ends[name] = entry["offset"] + x.size
      parts.setdefault(name, []).append(_local_copy(x).ravel())
      replicate = replicate or _replicated(x.sharding)
    else:
      entry["array"] = f"a{i}"
      arrays[entry["array"]] = x
    leaves.append(entry)
  packed = {name: _from_host(np.concatenate(group), replicate) for name, group in parts.items()}
  return arrays, packed, {"version": LAYOUT_VERSION, "leaves": leaves}


def _unpack_leaf(entry, arrays, packed_host, sharding):
  if "array" in entry:
    return arrays[entry["array"]]
  size = int(np.prod(entry["shape"], dtype=np.int64))
  value = packed_host[entry["packed"]][entry["offset"]:entry["offset"] + size].reshape(entry["shape"])
  return _from_host(value, sharding) if sharding is not None else value


def _nest(entries, values):
  """The nested containers of paths written by _path_json: dicts for keys and attributes,
  lists for indices (a list entry no leaf reaches, an empty container, becomes {})."""
  root = {}
  for entry, value in zip(entries, values):
    path, node = entry["path"], root
    for depth, here in enumerate(path):
      key = here["i"] if "i" in here else here.get("k", here.get("a"))
      new = value if depth == len(path) - 1 else ([] if "i" in path[depth + 1] else {})
      if isinstance(node, list):
        node.extend([None] * (key + 1 - len(node)))
        node[key] = new if node[key] is None else node[key]
        node = node[key]
      else:
        node = node.setdefault(key, new)

  def fill(node):
    if isinstance(node, list):
      return [{} if x is None else fill(x) for x in node]
    return {k: fill(v) for k, v in node.items()} if isinstance(node, dict) else node
  return fill(root)


class Checkpointer:
  """A thin CheckpointManager wrapper: `save(step, state, record)` / `restore`."""

  def __init__(self, directory, *, save_every: int, max_to_keep: int = 2, use_async: bool = True):
    self.directory = Path(directory).absolute()
    self.save_every = int(save_every)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, save_interval_steps=max(1, self.save_every),
        enable_async_checkpointing=use_async, create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(self, step: int, state, record: dict, *, force: bool = False) -> bool:
    """Starts saving `state` (a pytree of jax Arrays) and `record` (JSON) at `step`.
    The packed arrays are copied to the host before this returns (the step donates `state`)."""
    if not force and not self.manager.should_save(int(step)):
      return False
    arrays, packed, layout = pack(state)
    items = {"layout": ocp.args.JsonSave(layout), "record": ocp.args.JsonSave(record)}
    if arrays:
      items["state"] = ocp.args.StandardSave(arrays)
    if packed:
      items["packed"] = ocp.args.StandardSave(packed)
    return self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)

  def _is_packed(self, step: int) -> bool:
    return (self.directory / str(int(step)) / "layout").exists()

  def _layout(self, step: int) -> dict:
    layout = self.manager.restore(int(step), args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
    if layout.get("version") != LAYOUT_VERSION:
      raise ValueError(f"{self.directory / str(step)}: checkpoint layout version {layout.get('version')}, "
                       f"this code reads {LAYOUT_VERSION}")
    return layout

  def _restore_items(self, step, layout, array_targets, packed_sharding):
    """(unpacked arrays by name, host copies of the packed arrays by dtype, record)."""
    sizes = {}
    for entry in layout["leaves"]:
      if "packed" in entry:
        sizes[entry["packed"]] = sizes.get(entry["packed"], 0) + int(np.prod(entry["shape"], dtype=np.int64))
    items = {"record": ocp.args.JsonRestore()}
    if array_targets:
      items["state"] = ocp.args.StandardRestore(array_targets)
    if sizes:
      items["packed"] = ocp.args.StandardRestore(
          {name: jax.ShapeDtypeStruct((n,), jnp.dtype(name), sharding=packed_sharding) for name, n in sizes.items()})
    out = self.manager.restore(int(step), args=ocp.args.Composite(**items))
    packed_host = {name: _local_copy(x) for name, x in (out.get("packed") or {}).items()}
    return out.get("state") or {}, packed_host, out["record"]

  def restore(self, step: int, abstract_state):
    """(state, record) of `step`, arrays laid out as `abstract_state` says."""
    if not self._is_packed(step):  # written before packing
      out = self.manager.restore(
          int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                             record=ocp.args.JsonRestore()))
      return out["state"], out["record"]
    layout = self._layout(step)
    flat, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
    want = [_leaf_entry(p, x) for p, x in flat]
    got = [{k: e[k] for k in ("path", "shape", "dtype")} for e in layout["leaves"]]
    if want != got:
      k = next((k for k, (w, g) in enumerate(zip(want, got)) if w != g), min(len(want), len(got)))
      leaf = lambda leaves: leaves[k] if k < len(leaves) else "no leaf"
      raise ValueError(f"{self.directory / str(step)}: the checkpoint's state does not match this run's "
                       f"(leaf {k}: run {leaf(want)}, checkpoint {leaf(got)})")
    targets = {e["array"]: x for e, (_, x) in zip(layout["leaves"], flat) if "array" in e}
    arrays, packed_host, record = self._restore_items(step, layout, targets, _replicated(flat[0][1].sharding))
    leaves = [_unpack_leaf(e, arrays, packed_host, x.sharding) for e, (_, x) in zip(layout["leaves"], flat)]
    return jax.tree_util.tree_unflatten(treedef, leaves), record

  def restore_host(self, step: int):
    """(state, record) of `step` as numpy arrays in nested dicts and lists, without a target
    (namedtuples come back as dicts of their fields, tuples as lists)."""
    one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    if not self._is_packed(step):
      out = self.manager.restore(int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                                    record=ocp.args.JsonRestore()))
      return jax.tree.map(np.asarray, out["state"]), out["record"]
    layout = self._layout(step)
    targets = {e["array"]: jax.ShapeDtypeStruct(tuple(e["shape"]), jnp.dtype(e["dtype"]), sharding=one)
               for e in layout["leaves"] if "array" in e}
    arrays, packed_host, record = self._restore_items(step, layout, targets, one)
    values = [np.asarray(_unpack_leaf(e, arrays, packed_host, None)) for e in layout["leaves"]]
    return _nest(layout["leaves"], values), record

  def restore_record(self, step: int) -> dict:
    return self.manager.restore(int(step), args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()
