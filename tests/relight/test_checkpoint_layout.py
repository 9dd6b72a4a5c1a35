"""relight.checkpoint packs small replicated arrays into one array per dtype: what comes back
is what went in (values, structure, the target's shardings), on another mesh too, from an
async save whose arrays were deleted right after it started, and from a checkpoint written
before packing existed."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
from jax.sharding import NamedSharding, PartitionSpec as P

from relight import checkpoint as ckpt_lib

BIG = ckpt_lib.PACK_MAX_ELEMENTS + 8  # one element over: saved as its own array


def _mesh(n):
  return jax.make_mesh((n,), ("data",), devices=jax.devices()[:n],
                       axis_types=(jax.sharding.AxisType.Explicit,))


def _host_state():
  """Numpy leaves of every kind the train state has: nested dicts (int keys, as nnx.List
  params have), an optax chain state (an empty namedtuple, a namedtuple of arrays), bf16,
  int32 and f32 leaves, a scalar, one array over the packing size."""
  rng = np.random.default_rng(0)
  params = {"down": {0: {"kernel": rng.standard_normal((3, 4)).astype(np.float32)},
                     1: {"bias": rng.standard_normal(5).astype(np.float32)}},
            "big": rng.standard_normal(BIG).astype(np.float32),
            "half": rng.standard_normal((2, 8)).astype(jnp.bfloat16)}
  opt = optax.chain(optax.clip_by_global_norm(1.0), optax.scale_by_adam()).init(
      jax.tree.map(lambda x: np.zeros(x.shape, np.float32), params))
  opt = jax.tree.map(lambda x: np.asarray(x) + 1, opt)
  return {"params": params, "opt": opt, "step": np.int32(7),
          "sharded": rng.standard_normal((8, 2)).astype(np.float32)}


def _shardings(state, mesh):
  """Everything replicated over `mesh` except "sharded", split over its rows."""
  rep = NamedSharding(mesh, P())
  out = jax.tree.map(lambda _: rep, state)
  out["sharded"] = NamedSharding(mesh, P("data"))
  return out


def _place(host, shardings):
  return jax.tree.map(lambda x, s: jax.device_put(x, s), host, shardings)


def _assert_same(got, want):
  got_leaves, got_def = jax.tree.flatten(got)
  want_leaves, want_def = jax.tree.flatten(want)
  assert got_def == want_def
  for g, w in zip(got_leaves, want_leaves):
    assert np.asarray(g).dtype == np.asarray(w).dtype
    np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_round_trip_onto_another_mesh_after_the_source_arrays_are_gone(tmp_path):
  host = _host_state()
  state = _place(host, _shardings(host, _mesh(4)))
  ckpt = ckpt_lib.Checkpointer(tmp_path / "ck", save_every=1, use_async=True)
  assert ckpt.save(3, state, {"stage": 1})
  for leaf in jax.tree.leaves(state):  # as the next step's donation does
    leaf.delete()
  ckpt.wait()

  layout = json.loads((tmp_path / "ck" / "3" / "layout" / "metadata").read_text())
  kinds = {json.dumps(e["path"]): ("array" if "array" in e else e["packed"]) for e in layout["leaves"]}
  # Only the large arrays (params and both Adam moments) and the sharded one are orbax arrays of
  # their own; the rest is packed, one array per dtype.
  own = {path for path, kind in kinds.items() if kind == "array"}
  assert own == {path for path in kinds if '"big"' in path or path == json.dumps([{"k": "sharded"}])}
  assert len(own) == 4
  assert set(kinds.values()) == {"array", "float32", "bfloat16", "int32"}
  assert sorted(p.name for p in (tmp_path / "ck" / "3").iterdir() if p.is_dir()) == [
      "layout", "packed", "record", "state"]

  target_shardings = _shardings(host, _mesh(2))
  target = ckpt_lib.abstract_like(host, target_shardings)
  got, record = ckpt.restore(3, target)
  ckpt.close()
  assert record == {"stage": 1}
  _assert_same(got, host)
  for leaf, sharding in zip(jax.tree.leaves(got), jax.tree.leaves(target_shardings)):
    assert leaf.sharding == sharding


def test_restore_host_rebuilds_the_nesting_without_a_target(tmp_path):
  host = _host_state()
  ckpt = ckpt_lib.Checkpointer(tmp_path / "ck", save_every=1, use_async=False)
  ckpt.save(1, _place(host, _shardings(host, _mesh(2))), {"a": 1})
  got, record = ckpt.restore_host(1)
  ckpt.close()
  adam = host["opt"][1]
  # Written out by hand: namedtuples as dicts of their fields, tuples as lists, the empty
  # clipping state as {}.
  want = {"params": host["params"], "step": host["step"], "sharded": host["sharded"],
          "opt": [{}, {"count": adam.count, "mu": adam.mu, "nu": adam.nu}]}
  assert record == {"a": 1}
  _assert_same(got, want)


def test_a_checkpoint_written_before_packing_still_restores(tmp_path):
  host = _host_state()
  shardings = _shardings(host, _mesh(2))
  with ocp.CheckpointManager((tmp_path / "ck").absolute()) as mgr:  # the old format, as orbax wrote it
    mgr.save(5, args=ocp.args.Composite(state=ocp.args.StandardSave(_place(host, shardings)),
                                        record=ocp.args.JsonSave({"old": True})))
  ckpt = ckpt_lib.Checkpointer(tmp_path / "ck", save_every=1, use_async=False)
  got, record = ckpt.restore(5, ckpt_lib.abstract_like(host, shardings))
  assert record == {"old": True}
  _assert_same(got, host)
  got_host, _ = ckpt.restore_host(5)
  ckpt.close()
  np.testing.assert_array_equal(got_host["params"]["big"], host["params"]["big"])


def test_a_target_of_another_structure_is_refused_naming_the_checkpoint(tmp_path):
  host = _host_state()
  shardings = _shardings(host, _mesh(1))
  ckpt = ckpt_lib.Checkpointer(tmp_path / "ck", save_every=1, use_async=False)
  ckpt.save(2, _place(host, shardings), {})
  other = dict(host, params=dict(host["params"], half=np.zeros((2, 9), jnp.bfloat16)))
  with pytest.raises(ValueError, match=r"ck/2: the checkpoint's state does not match"):
    ckpt.restore(2, ckpt_lib.abstract_like(other, _shardings(other, _mesh(1))))
  ckpt.close()
