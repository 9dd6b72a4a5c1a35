"""The relight CLI: any N in groups that all include the reference; lit-alike
scenes are skipped with a message; export/load of an inference checkpoint."""
import json
import numpy as np
import pytest

import relight_tiny
from eval.importers import import_nerf_synthetic
from eval.scene import load_scene, load_split
from eval.toy_scene import write_toy_scene
from relight import cli
from relight import export as export_lib
from nerf_synthetic_folder import write_nerf_synthetic

# The module exports the trainer tests' shared run (conftest.tiny_run): it carries their xdist
# group, so the worker that made that run serves this module too and nothing is trained twice.
pytestmark = pytest.mark.xdist_group(relight_tiny.SHARED_RUN_GROUP)


@pytest.fixture(scope="module")
def checkpoint(tiny_run, tmp_path_factory):
  return cli.export(tiny_run.dir, tmp_path_factory.mktemp("cli") / "export")


def test_groups_cover_every_view_once_with_the_reference():
  assert cli.relight_groups(7, 0, 3) == [[0, 1, 2], [0, 3, 4], [0, 5, 6]]
  assert cli.relight_groups(6, 2, 4) == [[2, 0, 1, 3], [2, 4, 5]]
  with pytest.raises(ValueError):
    cli.relight_groups(4, 0, 1)


@pytest.mark.parametrize("reference", [0, 4])
def test_relights_a_scene_of_any_n_in_groups(checkpoint, tmp_path, reference, capsys):
  scene_dir = tmp_path / "in"
  write_toy_scene(scene_dir, num_train=7, num_test=2, size=32, seed=5)  # 7 lights
  out = tmp_path / "out"
  rc = cli.main(["relight", "--checkpoint", str(checkpoint), "--scene", str(scene_dir), "--out", str(out),
                 "--group-size", "3", "--steps", "2", "--reference", str(reference), "--no-progress"])
  assert rc == 0
  assert "in 3 groups" in capsys.readouterr().out
  src, dst = load_scene(scene_dir), load_scene(out)  # a valid scene folder
  groups = dst.provenance["relight"]["groups"]
  assert all(g[0] == reference for g in groups)
  assert sorted(v for g in groups for v in g[1:]) == sorted(set(range(7)) - {reference})
  ref_id = src.frames_in("train")[reference].illumination
  assert dst.illumination_ids("train") == [ref_id] * 7 and dst.reference_index == reference
  a, b = load_split(src, "train", color_space="srgb"), load_split(dst, "train", color_space="srgb")
  assert b.images.shape == a.images.shape and np.all(np.isfinite(b.images))
  np.testing.assert_array_equal(b.images[reference], a.images[reference])
  changed = [v for v in range(7) if v != reference and np.abs(b.images[v] - a.images[v]).max() > 1e-3]
  assert len(changed) == 6
  assert [f.name for f in dst.frames_in("test")] == [f.name for f in src.frames_in("test")]


def test_a_prior_needs_a_model_that_reads_the_lookup(checkpoint, tmp_path):
  """--prior guides the reference lookup: a model conditioned on something else refuses it, and
  nothing is written."""
  from eval import imageio
  from eval.errors import InputError
  scene_dir = tmp_path / "in"
  write_toy_scene(scene_dir, num_train=3, num_test=1, size=32, seed=5)
  for frame in load_scene(scene_dir).frames_in("train"):
    imageio.write_png(tmp_path / "prior" / f"{frame.name}.png", np.zeros((32, 32, 3)))
  assert not cli.load_model(checkpoint).record.get("reference_lookup_inputs")
  with pytest.raises(InputError, match="does not read one"):
    cli.relight_scene(checkpoint, scene_dir, tmp_path / "out", progress=False, prior=tmp_path / "prior")
  assert not (tmp_path / "out").exists()


def test_skips_a_scene_lit_alike(checkpoint, tmp_path, capsys):
  scene_dir = tmp_path / "alike"
  write_toy_scene(scene_dir, num_train=5, num_test=1, size=16, num_lights=1)
  rc = cli.main(["relight", "--checkpoint", str(checkpoint), "--scene", str(scene_dir),
                 "--out", str(tmp_path / "o"), "--no-progress"])
  assert rc == 0
  msg = capsys.readouterr().out
  assert "skipped" in msg and "illumination id 'light_00'" in msg
  a = load_split(load_scene(scene_dir), "train")
  b = load_split(load_scene(tmp_path / "o"), "train")
  np.testing.assert_array_equal(a.images, b.images)


def test_measured_consistency_test():
  rng = np.random.default_rng(0)
  base = rng.uniform(0.2, 0.8, (1, 8, 8, 3))
  same = np.repeat(base, 4, 0) * rng.uniform(0.98, 1.02, (4, 1, 1, 1))  # 2% exposure jitter
  assert cli.measured_lit_alike(same, None)[0]
  tinted = same.copy()
  tinted[2] *= np.array([1.3, 1.0, 0.7])  # a warm light on one view
  assert not cli.measured_lit_alike(tinted, None)[0]
  darker = same.copy()
  darker[1] *= 0.5
  assert not cli.measured_lit_alike(darker, None)[0]


def _imported_nerf_synthetic(root, lights, illumination=None):
  """One textured disc (alpha its mask) seen under each light's RGB factor, imported."""
  rng = np.random.default_rng(1)
  yy, xx = np.mgrid[:16, :16] + 0.5
  alpha = (np.hypot(xx - 8, yy - 8) < 6).astype(float)[..., None]
  albedo = rng.uniform(0.3, 0.7, (16, 16, 3))
  images = [np.concatenate([albedo * np.asarray(rgb), alpha], -1) for rgb in lights]
  write_nerf_synthetic(root, n=len(lights), w=16, h=16, images=images, illumination=illumination)
  scene = load_scene(import_nerf_synthetic(root).root)
  return scene, load_split(scene, "train", color_space="linear")


def test_skip_decision_trusts_known_ids_and_measures_unknown(tmp_path):
  varied = [(1.0, 1.0, 1.0), (1.0, 0.75, 0.5), (0.5, 0.75, 1.0), (0.4, 0.4, 0.4)]  # white, warm, cool, dim
  alike = [(0.9, 0.8, 0.7)] * 4
  # No per-frame ids in the transforms: unknown, so the measurement decides.
  scene, split = _imported_nerf_synthetic(tmp_path / "varied", varied)
  assert split.illumination_ids == [None] * 4
  assert cli.skip_reason(scene, split) is None  # visibly differently lit: relit
  scene, split = _imported_nerf_synthetic(tmp_path / "alike", alike)
  assert "measured consistency test passed" in cli.skip_reason(scene, split)
  # Known ids are trusted: one id on every frame is skipped, several ids are relit.
  scene, split = _imported_nerf_synthetic(tmp_path / "one_id", varied, illumination=["lamp"] * 4)
  assert "illumination id 'lamp'" in cli.skip_reason(scene, split)
  scene, split = _imported_nerf_synthetic(tmp_path / "two_ids", alike, illumination=["a", "a", "b", "b"])
  assert cli.skip_reason(scene, split) is None


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
  scene_dir = tmp_path / "s"
  write_toy_scene(scene_dir, num_train=3, num_test=1, size=16)
  rc = cli.main(["relight", "--checkpoint", str(tmp_path / "nope"), "--scene", str(scene_dir),
                 "--out", str(tmp_path / "o"), "--no-progress"])
  assert rc == 2 and "neither an export" in capsys.readouterr().err


def test_export_keys_match_list_indices_after_orbax():
  # nnx.List params have int keys; orbax restores them as strings: both must match.
  template = {"down": {0: {"w": np.zeros(2, np.float32)}, 1: {"w": np.zeros(3, np.float32)}}}
  restored = {"down": {"0": {"w": np.ones(2, np.float32)}, "1": {"w": np.full(3, 2.0, np.float32)}}}
  tree = export_lib.unflat(template, export_lib.flat(restored), "ckpt")
  np.testing.assert_array_equal(tree["down"][1]["w"], [2.0, 2.0, 2.0])
  with pytest.raises(Exception, match="lacks or mis-shapes"):
    export_lib.unflat({"down": {0: {"w": np.zeros(5)}}}, export_lib.flat(restored), "ckpt")


def test_a_new_export_keeps_what_was_kept_beside_an_earlier_one(tiny_run, tmp_path):
  """A rerun of export replaces an export folder whole: one that also holds other files (the
  shipped checkpoint keeps its logs and earlier runs' folders beside its weights) is refused,
  naming them, and left as it was; a bare export is replaced; --overwrite replaces either."""
  from eval.errors import InputError
  out = cli.export(tiny_run.dir, tmp_path / "e")
  cli.export(tiny_run.dir, out, steps=2, guidance=1.0)  # a finished export alone: replaced
  assert json.loads((out / cli.EXPORT_FILE).read_text())["inference"]["steps"] == 2
  (out / "earlier").mkdir()
  (out / "earlier" / "log.txt").write_text("ours")
  before = (out / cli.EXPORT_FILE).read_text()
  with pytest.raises(InputError, match="earlier"):
    cli.export(tiny_run.dir, out)
  assert (out / "earlier" / "log.txt").read_text() == "ours" and (out / cli.EXPORT_FILE).read_text() == before
  cli.export(tiny_run.dir, out, overwrite=True)
  assert not (out / "earlier").exists()


def test_change_blur_is_recorded_applied_to_the_change_and_validated(tiny_run, tmp_path):
  """An export's change_blur_px is the CLI's default; relit views are then the conditioning
  image plus scipy's masked Gaussian of the unfiltered model's change (inside the mask)."""
  import json
  from scipy import ndimage
  from relight import data as data_lib
  sigma = 1.5
  export = cli.export(tiny_run.dir, tmp_path / "blur", steps=2, guidance=1.0, change_blur_px=sigma)
  model = cli.load_model(export)
  assert cli.change_blur_default(model) == sigma
  size = model.image_size
  write_toy_scene(tmp_path / "s", num_train=4, num_test=1, size=size, seed=2)
  split = load_split(load_scene(tmp_path / "s"), "train", color_space="srgb")
  inputs = np.clip(split.images, 0, 1) * 2 - 1
  masks = np.ones(inputs.shape[:3]) if split.masks is None else split.masks
  masks = (masks > 0.5).astype(np.float64)
  args = (model, inputs, split.camera_to_world, split.intrinsics, 0, 4)
  kw = dict(steps=2, guidance=1.0, sampler="ddim", masks=masks)
  plain = cli.relight_views(*args, **kw, change_blur_px=0.0)
  smoothed = cli.relight_views(*args, **kw)  # the export's default
  cond = data_lib.color_transferred(inputs, masks, 0) if model.record.get("color_transfer_inputs") else inputs
  blur = lambda x: ndimage.gaussian_filter(x, sigma, mode="constant")
  for v in (1, 2, 3):
    change = plain[v] - cond[v]
    want = cond[v] + np.stack([blur(change[..., c] * masks[v]) for c in range(3)], -1) / blur(masks[v])[..., None]
    want = np.clip(np.where(masks[v][..., None] > 0, want, plain[v]), -1, 1)
    np.testing.assert_allclose(smoothed[v], want, atol=1e-5)
    assert np.abs(smoothed[v] - plain[v]).max() > 1e-3  # the filter did something
  record_path = export / cli.EXPORT_FILE
  record = json.loads(record_path.read_text())
  record["inference"]["change_blur_px"] = -1.0
  record_path.write_text(json.dumps(record))
  with pytest.raises(cli.InputError, match="change_blur_px"):
    cli.load_model(export)
  with pytest.raises(SystemExit):
    cli.main(["relight", "--checkpoint", str(export), "--scene", str(tmp_path / "s"),
              "--out", str(tmp_path / "o"), "--change-blur-px", "-1"])
