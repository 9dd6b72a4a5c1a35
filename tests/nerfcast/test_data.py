"""Ray data: near/far against analytic ray-sphere geometry, image sets, skips."""
import dataclasses
import shutil

import numpy as np
import pytest
from flax import nnx

from eval import imageio
from eval.errors import InputError
from eval.scene import load_scene, save_scene
from eval.toy_scene import write_toy_scene
import camera_reference
from nerfcast import data as data_lib
from nerfcast import skips
from nerfcast.model import NerfCastConfig


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
  root = tmp_path_factory.mktemp("toy") / "scene"
  write_toy_scene(root, num_train=4, num_test=2, size=16)
  return root


def test_scene_rays_project_back_onto_their_pixel_centres(toy):
  """Brute force, pixel by pixel: every training ray of the scene projects (the frame's
  inverted pose, then its K) onto its own pixel's centre, in front of the camera."""
  data = data_lib.SceneData(toy, load_test=False)
  frames = load_scene(toy).frames_in("train")
  c2w = np.stack([f.camera_to_world for f in frames])
  k = np.stack([f.intrinsics.matrix() for f in frames])
  n, h, w = data.train.shape
  assert n == len(frames)
  camera_reference.check_rays(data.train.rays["origins"], data.train.rays["directions"], c2w, k,
                              camera_reference.pixel_centres(h, w))


def test_near_far_enclose_the_bounds_for_every_ray(toy):
  data = data_lib.SceneData(toy, data_lib.DataConfig(hull_resolution=0))  # the hull: test_hull_narrows...
  rays = data_lib.flatten(data.train.rays)
  o, d = rays["origins"].astype(np.float64), rays["directions"].astype(np.float64)
  c, r = np.asarray(data.center), data.radius
  # Analytic ray / sphere intersection: every hit of the bounding sphere lies within [near, far].
  b = np.sum((o - c) * d, -1)
  disc = b * b - (np.sum((o - c) ** 2, -1) - r * r)
  hit = disc > 0
  assert hit.any() and (~hit).any()
  t0, t1 = -b - np.sqrt(np.maximum(disc, 0)), -b + np.sqrt(np.maximum(disc, 0))
  assert np.all(rays["near"][hit, 0] <= t0[hit] + 1e-5)
  assert np.all(rays["far"][hit, 0] >= t1[hit] - 1e-5)
  assert np.all(rays["near"] > 0) and np.all(rays["far"] > rays["near"])
  np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
  # Ray k of image i carries image id i; test rays carry the reference's id.
  ids = data.train.rays["image_ids"]
  assert np.all(ids == np.arange(4)[:, None, None])
  assert np.all(data.test.rays["image_ids"] == data.reference_index)
  # Unbounded (contraction): the far plane moves out.
  data.set_bounded(False)
  assert np.all(data_lib.flatten(data.train.rays)["far"] > rays["far"] * 2)


def test_hull_narrows_rays_to_the_object_and_batches_only_those(tmp_path):
  """Masked scene: every object pixel (train and test) keeps an interval inside the sphere's,
  most background pixels are emptied, and training batches hold only rays that meet the hull."""
  root = tmp_path / "toy"
  write_toy_scene(root, num_train=8, num_test=3, size=24)
  data = data_lib.SceneData(root)
  plain = data_lib.SceneData(root, data_lib.DataConfig(hull_resolution=0))
  assert data.hull is not None and plain.hull is None
  for split, ref in ((data.train, plain.train), (data.test, plain.test)):
    near, far = split.rays["near"][..., 0], split.rays["far"][..., 0]
    obj = split.mask > 0.5
    assert np.all(far[obj] > near[obj]), "an object pixel lost its interval"
    assert np.all(near >= ref.rays["near"][..., 0] - 1e-6) and np.all(far <= ref.rays["far"][..., 0] + 1e-6)
    assert np.mean(far[~obj] > near[~obj]) < 0.6
    # The toy sphere (radius 0.5 at the origin): its analytic hits lie inside the narrowed interval.
    o, d = split.rays["origins"][obj].astype(np.float64), split.rays["directions"][obj].astype(np.float64)
    b = np.sum(o * d, -1)
    t_hit = -b - np.sqrt(np.maximum(b * b - (np.sum(o * o, -1) - 0.25), 0))
    assert np.all(near[obj] <= t_hit + 1e-5) and np.all(far[obj] >= t_hit - 1e-5)
  batches = data_lib.RayBatches(data, 64)
  assert batches.num_rays == int(np.sum(data.train.rays["far"] > data.train.rays["near"]))
  batch = batches.batch(0)
  assert np.all(batch["far"] > batch["near"])


def test_hull_cache_is_reused_while_its_key_matches_and_recarved_otherwise(tmp_path, monkeypatch, caplog):
  from nerfcast import hull as hull_lib
  root = tmp_path / "toy"
  write_toy_scene(root, num_train=6, num_test=2, size=20)
  cache = tmp_path / "run" / "hull.npz"
  first = data_lib.SceneData(root, hull_cache=cache)
  assert first.hull_carved and not cache.exists()  # written only when asked (the run folder is the run's)
  first.save_hull_cache()
  split, cfg = first.train_split, first.config
  with np.load(cache) as f:  # keyed by what the carve read
    assert str(f["key"]) == hull_lib.cache_key(split.masks, split.intrinsics, split.camera_to_world, *first.box(),
                                                cfg.hull_resolution, cfg.hull_margin_px)
  carved = hull_lib.carve  # the independent reference for every load below
  carves = []
  monkeypatch.setattr(hull_lib, "carve", lambda *a, **k: carves.append(k) or carved(*a, **k))

  second = data_lib.SceneData(root, hull_cache=cache)
  assert not carves and not second.hull_carved
  np.testing.assert_array_equal(second.hull, carved(split.masks, split.intrinsics, split.camera_to_world,
                                                    *first.box(), resolution=cfg.hull_resolution,
                                                    margin_px=cfg.hull_margin_px))
  for key in ("near", "far"):
    np.testing.assert_array_equal(second.train.rays[key], first.train.rays[key])
    np.testing.assert_array_equal(second.test.rays[key], first.test.rays[key])
  second.set_bounded(True)  # once per load, whatever asks again
  assert not carves

  # Another margin is another hull: carved again, and the cache rewritten under the new key.
  wider = data_lib.SceneData(root, data_lib.DataConfig(hull_margin_px=3.0), hull_cache=cache)
  assert len(carves) == 1 and carves[0]["margin_px"] == 3.0 and wider.hull.sum() > first.hull.sum()
  wider.save_hull_cache()
  assert data_lib.SceneData(root, data_lib.DataConfig(hull_margin_px=3.0), hull_cache=cache).hull_carved is False
  assert len(carves) == 1

  # A damaged cache is named in the log and carved again, never a traceback.
  for damage in (b"not a zip file", cache.read_bytes()[:200]):
    cache.write_bytes(damage)
    caplog.clear()
    again = data_lib.SceneData(root, hull_cache=cache)
    assert again.hull_carved and "unreadable" in caplog.text and str(cache) in caplog.text
    np.testing.assert_array_equal(again.hull, first.hull)
    again.save_hull_cache()
    assert not data_lib.SceneData(root, hull_cache=cache).hull_carved
  # A readable file that holds no hull of this size: carved again too.
  np.savez(cache, key=np.asarray("x"), occupancy=np.zeros((3, 3, 3)))
  caplog.clear()
  assert data_lib.SceneData(root, hull_cache=cache).hull_carved and f"not {cfg.hull_resolution}^3 bool" in caplog.text
  assert not list(cache.parent.glob(".hull*"))  # atomic writes left no temporary files


def test_image_set_selects_the_extra_images_and_errors_name_the_file(toy, tmp_path):
  root = tmp_path / "scene"
  shutil.copytree(toy, root)
  scene = load_scene(root)
  for f in scene.frames_in("train"):
    imageio.write_png(root / "relit" / f"{f.name}.png", np.full((16, 16, 3), 0.25, np.float32))
    f.extra_images["relit_gt"] = f"relit/{f.name}.png"
  save_scene(scene)
  raw = data_lib.SceneData(root)
  relit = data_lib.SceneData(root, data_lib.DataConfig(image_set="relit_gt"))
  m = relit.train.mask[..., None]
  # Inside the masks: the relit pixels (0.25, 8-bit quantised); outside: the known background.
  np.testing.assert_allclose(relit.train.rgb * m, np.broadcast_to(0.25 * m, relit.train.rgb.shape), atol=1 / 255)
  assert not np.allclose(raw.train.rgb, relit.train.rgb)
  np.testing.assert_array_equal(relit.test.rgb, raw.test.rgb)  # test views: the frames' own images
  with pytest.raises(InputError, match="no 'relit_xx' image"):
    data_lib.SceneData(root, data_lib.DataConfig(image_set="relit_xx"))
  batches = data_lib.RayBatches(relit, 32)
  with pytest.raises(InputError, match="batch_size"):
    batches.restore({"seed": 0, "next_step": 3, "batch_size": 64})


def test_skips_follow_the_scene_and_are_logged(toy, tmp_path, caplog):
  data = data_lib.SceneData(toy)
  cfg = NerfCastConfig(appearance="shading_embedding", cast_reflections=True, bounded_box=False)
  # The toy sphere is marked 'standard' but has Blinn-Phong highlights (saturated in its
  # PNGs): a label is no evidence, the measurement is unsure, so cone casting stays.
  with caplog.at_level("INFO", logger="nerfcast.skips"):
    out, messages = skips.apply_skips(cfg, data)
  assert out.cast_reflections is True and out.bounded_box is True
  assert "cone casting kept: unsure" in caplog.text and "saturated" in caplog.text
  assert out.appearance == "shading_embedding"  # the toy frames are lit differently
  assert len(messages) == 1 and all(m in caplog.text for m in messages)
  # The same scene declaring a diffuse material (as datagen's provenance does): no cones.
  root = tmp_path / "diffuse"
  shutil.copytree(toy, root)
  scene = load_scene(root)
  scene.provenance["asset"] = {"parts": [{"material": {"kind": "diffuse"}}]}
  save_scene(scene)
  data = data_lib.SceneData(root)
  out, messages = skips.apply_skips(cfg, data)
  assert out.cast_reflections is False and any("every material" in m for m in messages)
  # Disabled: nothing changes.
  same, none = skips.apply_skips(cfg, data, skips.SkipConfig(enabled=False))
  assert same == cfg and none == []
  # All lit alike and marked shiny: embeddings go, cone casting stays.
  root = tmp_path / "alike"
  shutil.copytree(toy, root)
  scene = load_scene(root)
  for f in scene.frames:
    f.illumination = "light_00"
  scene.material_class = "shiny"
  save_scene(scene)
  out, messages = skips.apply_skips(cfg, data_lib.SceneData(root))
  assert out.appearance == "none" and out.cast_reflections is True
  assert any("illumination" in m for m in messages)
  # The same scene as relight writes it (harmonized to one id): embeddings are kept.
  scene.provenance["relight"] = {"reference": 0}
  save_scene(scene)
  out, messages = skips.apply_skips(cfg, data_lib.SceneData(root))
  assert out.appearance == "shading_embedding"
  assert not any("illumination" in m for m in messages)


def test_a_variant_named_in_gin_runs_as_named(toy, tmp_path, caplog):
  # A diffuse scene fit on its relit_gt set: both the cone and the embeddings rule apply,
  # but full.gin names cast_reflections and appearance, so only the unnamed box changes.
  from pathlib import Path
  from nerfcast import train as train_lib
  root = tmp_path / "named"
  shutil.copytree(toy, root)
  scene = load_scene(root)
  scene.provenance["asset"] = {"parts": [{"material": {"kind": "diffuse"}}]}
  for f in scene.frames:
    if f.split == "train":
      f.extra_images = {"relit_gt": f.image}
  save_scene(scene)
  data = data_lib.SceneData(root, data_lib.DataConfig(image_set="relit_gt"))
  gin_dir = Path(__file__).resolve().parents[2] / "gin_configs" / "nerfcast"
  try:
    train_lib.parse_gin([gin_dir / "cpu_small.gin", gin_dir / "full.gin"])
    with caplog.at_level("INFO", logger="nerfcast.skips"):
      out, messages = skips.apply_skips(NerfCastConfig(), data)
    assert out.cast_reflections is True and out.appearance == "shading_embedding"
    assert [m.split("=")[0] for m in messages] == ["bounded_box"]
    assert caplog.text.count("skip declined") == 2
    # Without a variant file the same rules change the defaults.
    train_lib.parse_gin([gin_dir / "cpu_small.gin"])
    out, messages = skips.apply_skips(NerfCastConfig(), data)
    assert out.cast_reflections is False and out.appearance == "none" and len(messages) == 3
  finally:
    train_lib.parse_gin([], [])


def test_ground_truth_relit_set_drops_embeddings(toy, tmp_path):
  # Fitting the frames' relit_gt images (all under the reference lighting by construction):
  # no per-image embeddings, although the frames' own images are lit differently.
  root = tmp_path / "with_sets"
  shutil.copytree(toy, root)
  scene = load_scene(root)
  for f in scene.frames:
    if f.split == "train":
      f.extra_images = {"relit_gt": f.image, "relit_perturbed": f.image}
  save_scene(scene)
  cfg = NerfCastConfig(appearance="shading_embedding")
  out, messages = skips.apply_skips(cfg, data_lib.SceneData(root, data_lib.DataConfig(image_set="relit_gt")))
  assert out.appearance == "none" and any("'relit_gt'" in m for m in messages)
  out, _ = skips.apply_skips(cfg, data_lib.SceneData(root, data_lib.DataConfig(image_set="relit_perturbed")))
  assert out.appearance == "shading_embedding"


def test_diffuse_measurement():
  rng = np.random.default_rng(0)
  diffuse = 0.4 + 0.1 * rng.random((2, 8, 8, 3)).astype(np.float32)
  shiny = diffuse.copy()
  shiny[:, :2, :2] = 5.0  # highlights, 1/16 of the pixels
  assert skips.peak_ratio(diffuse, None) < 3.0 < skips.peak_ratio(shiny, None)
  mask = np.zeros((2, 8, 8), np.float32)
  mask[:, 4:, 4:] = 1  # the highlights are outside the mask: the object is diffuse
  assert skips.peak_ratio(shiny, mask) < 3.0


def test_normal_field_only_for_images_lit_alike(toy, tmp_path, caplog):
  """normal_field "auto" (cpu_small's) is the skip rule's to resolve, by the fitted images'
  lighting, not by the embeddings. The toy scene's frames are lit differently: the field is
  left out and listed as a skip; so it is for the same frames given one id by relight
  (harmonized: lit alike only approximately). Given one id by datagen (lit alike) it becomes
  True, also where the variant keeps per-image embeddings (full.gin names appearance, as the
  bench's mirror runs do); so it does with the rule off or skips off; a named True is kept on
  the scene lit differently. The trainer builds the field exactly when it is True."""
  from nerfcast import skips as skips_lib
  from nerfcast import train as train_lib
  cfg = NerfCastConfig(normal_field="auto", normal_field_levels=2, normal_field_log2_table=8, num_samples=(8, 8),
                       grid_levels=2, grid_max_resolution=16, density_width=8, color_width=8, shading_mlp_width=8)
  alike, harmonized = tmp_path / "alike", tmp_path / "harmonized"
  for root in (alike, harmonized):
    shutil.copytree(toy, root)
    scene = load_scene(root)
    for f in scene.frames:
      f.illumination = "light_00"
    if root == harmonized:
      scene.provenance["relight"] = {"reference": 0}
    save_scene(scene)
  data = {root: data_lib.SceneData(root) for root in (toy, alike, harmonized)}
  for root in (toy, harmonized):
    caplog.clear()
    with caplog.at_level("WARNING", logger="nerfcast.skips"):
      out, messages = skips_lib.apply_skips(cfg, data[root])
    assert out.per_image_embeddings and out.normal_field is False, root
    assert any(m.startswith("normal_field=False") for m in messages) and "no normal field" in caplog.text
  for root, config, fields in [(alike, cfg, {}),
                               (alike, cfg, {"no_embeddings_if_lit_alike": False}),  # embeddings kept
                               (toy, cfg, {"no_normal_field_if_lit_differently": False}),
                               (toy, cfg, {"enabled": False}),
                               (toy, dataclasses.replace(cfg, normal_field=True), {})]:
    out, messages = skips_lib.apply_skips(config, data[root], skips_lib.SkipConfig(**fields))
    assert out.normal_field is True and out.per_image_embeddings, (root, fields)
    assert not any(m.startswith("normal_field") for m in messages), (root, fields)
  assert out.appearance == "shading_embedding"  # the named True on frames lit differently
  # Without reflections nothing reads the field: "auto" resolves to False, unlisted.
  out, messages = skips_lib.apply_skips(dataclasses.replace(cfg, reflections=False), data[toy])
  assert out.normal_field is False and not any(m.startswith("normal_field") for m in messages)
  with pytest.raises(ValueError, match="normal_field"):
    NerfCastConfig(normal_field="yes")
  # The trainer builds the field as resolved (construction only, no step compiled).
  one_device = train_lib.TrainConfig(num_devices=1)
  for root, has_field in ((toy, False), (alike, True)):
    trainer = train_lib.Trainer(root, model_config=cfg, train_config=one_device)
    assert trainer.model_config.normal_field is has_field
    assert ("normal_grid" in nnx.to_pure_dict(trainer.model_state)) == has_field
    assert any(s.startswith("normal_field=False") for s in trainer.skips) == (not has_field)


def test_hull_normal_prior_needs_a_hull_and_reflections(toy, caplog):
  """With a hull the rays carry unit outward hull normals (facing the camera: n . d < 0) where
  they meet it; without a hull (hull_resolution = 0) the prior is skipped and listed; a run
  without reflections leaves it out unlisted. Trainer construction only (no step compiled)."""
  from nerfcast import train as train_lib
  cfg = NerfCastConfig(hull_normal_prior=True, num_samples=(8, 8), grid_levels=2,
                       grid_max_resolution=16, density_width=8, color_width=8, shading_mlp_width=8)
  trainer = train_lib.Trainer(toy, model_config=cfg, train_config=train_lib.TrainConfig(num_devices=1))
  assert trainer.model_config.hull_normal_prior
  rays = trainer.data.train.rays
  n, d = rays["hull_normals"], rays["directions"]
  hit = (rays["far"] > rays["near"])[..., 0]
  # A ray that only grazes the grown hull may never reach the blurred hull's 1/2 level: zero too.
  has = np.linalg.norm(n, axis=-1) > 0
  assert np.all(n[~hit] == 0) and not np.any(has & ~hit) and np.mean(has[hit]) > 0.9
  assert np.allclose(np.linalg.norm(n[has], axis=-1), 1.0, atol=1e-5)
  assert np.mean(np.sum(n[has] * d[has], -1) < 0) > 0.99
  with caplog.at_level("WARNING", logger="nerfcast.train"):
    trainer = train_lib.Trainer(toy, model_config=cfg, train_config=train_lib.TrainConfig(num_devices=1),
                                data_config=data_lib.DataConfig(hull_resolution=0))
  assert not trainer.model_config.hull_normal_prior and "hull_normals" not in trainer.data.train.rays
  assert any("without the hull prior" in s for s in trainer.skips) and "without the hull prior" in caplog.text
  trainer = train_lib.Trainer(toy, model_config=dataclasses.replace(cfg, reflections=False, cast_reflections=False),
                              train_config=train_lib.TrainConfig(num_devices=1))
  assert not trainer.model_config.hull_normal_prior and "hull_normals" not in trainer.data.train.rays
  assert not any("hull prior" in s for s in trainer.skips)
