"""Reference lookup (relight.lookup) against analytic spheres: a mirror and a matte sphere
under smooth environments, where each view's image under the reference's light is known in
closed form."""
import numpy as np
import pytest

from eval import cameras, imageio
from eval.scene import Bounds, Frame, Intrinsics, Scene, save_scene
from relight import baselines, lookup

SIZE = 32
RADIUS = 0.5


def _env(k, u):
  """A smooth environment per light k: colour [..., 3] of direction u [..., 3] (unit)."""
  if k == 0:  # the reference's: a sky gradient along z with a warm side along +x
    c = np.stack([0.55 + 0.3 * u[..., 2] + 0.1 * u[..., 0], 0.5 + 0.35 * u[..., 2], 0.45 + 0.4 * u[..., 2]], -1)
  else:  # others: lit from elsewhere, in other colours
    rng = np.random.default_rng(k)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = u @ axis
    c = (0.5 + 0.25 * rng.random(3)) + np.outer(t.reshape(-1), 0.3 + 0.2 * rng.random(3)).reshape(u.shape)
  return np.clip(c, 0.0, 1.0)


def _hits(intr, c2w, size):
  """(hit [S, S], normal, direction [S, S, 3]) of the sphere at each pixel centre."""
  rays = cameras.pixel_rays(intr.matrix()[None], c2w[None], size, size)
  o, d = rays["origins"][0].astype(np.float64), rays["directions"][0].astype(np.float64)
  b = np.sum(o * d, -1)
  disc = b * b - (np.sum(o * o, -1) - RADIUS**2)
  t = -b - np.sqrt(np.maximum(disc, 0.0))
  n = o + t[..., None] * d
  return disc > 0, n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), d


def _sphere_views(num, seed=0, supersample=4):
  """(intrinsics, c2w, coverage [S, S] anti-aliased, centre hit, normal, direction) per view:
  datagen's masks are coverage, which the soft hull reads (binary masks give a hull whose
  normals are off by about 17 degrees here, too coarse to read a mirror by)."""
  rng = np.random.default_rng(seed)
  focal = SIZE * 1.2
  intr = Intrinsics(focal, focal, SIZE / 2, SIZE / 2, SIZE, SIZE)
  fine = Intrinsics(focal * supersample, focal * supersample, SIZE * supersample / 2, SIZE * supersample / 2,
                    SIZE * supersample, SIZE * supersample)
  out = []
  for _ in range(num):
    v = rng.normal(size=3)
    v[2] = abs(v[2]) * 0.8 + 0.1
    c2w = cameras.look_at(2.5 * v / np.linalg.norm(v), np.zeros(3))
    hit, n, d = _hits(intr, c2w, SIZE)
    coverage = _hits(fine, c2w, SIZE * supersample)[0].reshape(SIZE, supersample, SIZE, supersample).mean((1, 3))
    out.append((intr, c2w, coverage, hit, n, d))
  return out


def _write_scene(root, views, images):
  frames = []
  for k, ((intr, c2w, coverage, _, _, _), image) in enumerate(zip(views, images)):
    name = f"train_{k:03d}"
    imageio.write_image(root / "images" / f"{name}.png", image, color_space="srgb")
    imageio.write_png(root / "masks" / f"{name}.png", coverage[..., None].astype(np.float32))
    frames.append(Frame(name=name, image=f"images/{name}.png", mask=f"masks/{name}.png", color_space="srgb",
                        intrinsics=intr, camera_to_world=c2w, split="train", illumination=f"light_{k:02d}",
                        is_reference=k == 0))
  save_scene(Scene(root=root, name="sphere", frames=frames, bounds=Bounds("sphere", (0, 0, 0), 0.6),
                   material_class="shiny", illuminations={f"light_{k:02d}": {"map": None} for k in range(len(views))}))


def _psnr(a, b, where):
  return -10 * np.log10(np.mean((a[where] - b[where]) ** 2))


def _interior(hit):
  """The mask eroded by 2 px: away from the silhouette, where the hull's normals are reliable."""
  out = hit.copy()
  for _ in range(2):
    p = np.pad(out, 1)
    out = out & p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
  return out


# Median / least gain in dB over colour transfer across the 23 views (measured 2026-12-24: mirror
# 3.01 / 1.04 on the hull's normals, 5.37 / 1.35 on the exact ones; matte 0.55 / -0.77 and 1.48 /
# 0.31). The matte gain is small: half the lookup reads by reflected direction, right for the
# held-out set's mirrors and wrong for a matte sphere.
MIN_MEDIAN_GAIN = {("mirror", "hull"): 2.0, ("mirror", "exact"): 4.0, ("matte", "hull"): 0.3, ("matte", "exact"): 1.0}


@pytest.mark.parametrize("material", ["mirror", "matte"])
def test_lookup_relights_analytic_spheres_closer_than_colour_transfer(material, tmp_path):
  """Each view's image under the reference's environment is env_0(r) for a mirror (r the
  reflected direction) and a function of n for the matte sphere; the lookup from the
  reference view alone, on the hull of the masks (and on the exact normals), must be closer
  than colour transfer, and leave the reference view and the background alone."""
  views = _sphere_views(24)
  if material == "mirror":
    shade = lambda k, n, d: _env(k, d - 2 * np.sum(d * n, -1, keepdims=True) * n)
  else:  # a matte surface: its colour a function of the normal alone, under each light
    shade = lambda k, n, d: 0.2 + 0.7 * _env(k, n)
  images = [np.where(h[..., None], shade(k, n, d), 0.0) for k, (_, _, _, h, n, d) in enumerate(views)]
  targets = np.stack([np.where(h[..., None], shade(0, n, d), 0.0) for (_, _, _, h, n, d) in views])
  _write_scene(tmp_path / "s", views, images)
  masks = np.stack([c for (_, _, c, _, _, _) in views]).astype(np.float64)
  colors = baselines.color_transfer(np.stack(images), masks, 0)
  geometry = lookup.view_geometry(tmp_path / "s", SIZE)
  assert geometry is not None
  normals, directions, hit = geometry
  exact = np.stack([n for (_, _, _, _, n, _) in views])
  for name, n in (("hull", normals), ("exact", exact)):
    out = lookup.reference_lookup(colors, masks, n, directions, hit, 0)
    assert np.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    np.testing.assert_array_equal(out[0], colors[0])  # the reference as it is
    np.testing.assert_array_equal(out[masks == 0], colors[masks == 0])  # the background
    gains = []
    for v in range(1, len(views)):
      where = _interior(masks[v] > 0.999) & hit[v]
      gains.append(_psnr(out[v], targets[v], where) - _psnr(colors[v], targets[v], where))
    assert np.median(gains) > MIN_MEDIAN_GAIN[material, name], (name, np.round(gains, 2))
    if material == "mirror":
      assert min(gains) > 0, (name, np.round(gains, 2))


def test_lookup_keeps_views_it_cannot_read_and_survives_degenerate_geometry():
  """No hull hit, zero-length normals, an empty reference: colours come back, finite."""
  rng = np.random.default_rng(0)
  colors = rng.random((3, 8, 8, 3))
  masks = np.ones((3, 8, 8))
  normals = np.zeros((3, 8, 8, 3))  # zero-length: no direction to read
  directions = np.tile(np.array([0.0, 0.0, -1.0]), (3, 8, 8, 1))
  hit = np.zeros((3, 8, 8), bool)
  np.testing.assert_array_equal(lookup.reference_lookup(colors, masks, normals, directions, hit, 0), colors)
  hit[:] = True  # claimed hits with zero normals: weights underflow, nothing is NaN
  out = lookup.reference_lookup(colors, masks, normals, directions, hit, 1)
  assert np.isfinite(out).all()
  for pixel in (0.0, np.nan):  # every point seen at the reference's corner, or none seen
    guide = np.full((3, 8, 8, 2), pixel)
    guided = lookup.reference_lookup(colors, masks, normals, directions, hit, 1, reference_pixels=guide,
                                     chroma_sigma=1e-3)  # weights that underflow fall back to the unguided mean
    np.testing.assert_allclose(guided, out, atol=1e-6)
  empty_ref = masks.copy()
  empty_ref[2] = 0
  np.testing.assert_array_equal(lookup.reference_lookup(colors, empty_ref, normals, directions, hit, 2), colors)


def test_scene_lookup_caches_and_a_scene_without_masks_gets_colour_transfer(tmp_path):
  import os
  from eval.scene import load_scene
  from relight import data as data_lib
  import relight_tiny
  relight_tiny.write_toy_dataset(tmp_path / "ds", num_scenes=1, num_train=5, size=16)
  (tmp_path / "ds" / "scenes" / "toy_000").rename(tmp_path / "s")
  arrays = data_lib.load_scene_arrays(tmp_path / "s", 16)
  first = lookup.scene_lookup(tmp_path / "s", arrays.inputs, arrays.masks, 0, cache_dir=tmp_path / "c")
  transfer = data_lib.color_transferred(arrays.inputs, arrays.masks, 0)
  assert np.abs(first[1:] - transfer[1:]).max() > 1e-2  # it read the reference
  np.testing.assert_array_equal(first[0], arrays.inputs[0])
  (cached,) = list((tmp_path / "c").glob("*.npy"))
  np.save(cached, np.zeros_like(first))  # what the cache holds is what comes back
  again = lambda: lookup.scene_lookup(tmp_path / "s", arrays.inputs, arrays.masks, 0, cache_dir=tmp_path / "c")
  assert not again().any()
  scene_file = tmp_path / "s" / "scene.json"
  os.utime(scene_file, ns=(scene_file.stat().st_atime_ns, scene_file.stat().st_mtime_ns + 10**9))
  np.testing.assert_allclose(again(), first, atol=1e-6)  # a changed scene is looked up again
  np.testing.assert_allclose(data_lib.load_scene_arrays(tmp_path / "s", 16, reference_lookup=True).lookup,
                             first, atol=1e-6)
  scene = load_scene(tmp_path / "s")
  for frame in scene.frames:
    frame.mask = None  # no masks: no hull, so colour transfer alone
  save_scene(scene)
  np.testing.assert_allclose(lookup.scene_lookup(tmp_path / "s", arrays.inputs, np.ones(arrays.masks.shape), 0),
                             data_lib.color_transferred(arrays.inputs, np.ones(arrays.masks.shape), 0), atol=1e-6)


def test_the_lookups_parts_tell_a_mirror_from_a_matte_surface(tmp_path):
  """With `context` the lookup also gives its parts (CONTEXT_PARTS): the first is the lookup
  itself, the normal and reflected parts average to it (where nothing is clipped), the last is
  the colour-transferred view; on the analytic spheres the reflected part is the closer one for
  the mirror, and much less so for the matte surface: the parts differ by material, which is
  what a model reading them can learn to weigh."""
  views = _sphere_views(16, seed=1)
  masks = np.stack([c for (_, _, c, _, _, _) in views]).astype(np.float64)
  closer = {}
  for material, shade in (("mirror", lambda k, n, d: _env(k, d - 2 * np.sum(d * n, -1, keepdims=True) * n)),
                          ("matte", lambda k, n, d: 0.2 + 0.7 * _env(k, n))):
    images = [np.where(h[..., None], shade(k, n, d), 0.0) for k, (_, _, _, h, n, d) in enumerate(views)]
    targets = np.stack([np.where(h[..., None], shade(0, n, d), 0.0) for (_, _, _, h, n, d) in views])
    _write_scene(tmp_path / material, views, images)
    colors = baselines.color_transfer(np.stack(images), masks, 0)
    geometry = lookup.view_geometry(tmp_path / material, SIZE)
    parts = lookup.reference_lookup(colors, masks, *geometry, 0, context=True)
    assert parts.shape == colors.shape[:3] + (3 * len(lookup.CONTEXT_PARTS),)
    out, by_n, by_r, ct = (parts[..., k:k + 3] for k in range(0, 12, 3))
    np.testing.assert_array_equal(out, lookup.reference_lookup(colors, masks, *geometry, 0))
    np.testing.assert_array_equal(ct, np.clip(colors, 0, 1))
    inside = ((by_n > 0) & (by_n < 1) & (by_r > 0) & (by_r < 1)).all(-1)
    np.testing.assert_allclose((0.5 * (by_n + by_r))[inside], out[inside], atol=1e-12)
    gain = []
    for v in range(1, len(views)):
      where = _interior(masks[v] > 0.999) & geometry[2][v]
      gain.append(_psnr(by_r[v], targets[v], where) - _psnr(by_n[v], targets[v], where))
    closer[material] = np.median(gain)
  # Median dB of the reflected part over the normal one (2026-12-24): mirror 1.84, matte 0.56.
  # The matte sphere's smooth environments make the two alike; the reference sees half its normals.
  assert closer["mirror"] > 1.0 and closer["matte"] < closer["mirror"] - 0.8, closer


def test_a_widened_unet_computes_what_it_did():
  """unet.widen_conv_in: a model of context_sets 0 given zero input weights for 3 more sets is
  the same function, whatever the context latents; other config changes do not widen."""
  import dataclasses
  import jax
  import jax.numpy as jnp
  from flax import nnx
  import relight_tiny
  from relight import export as export_lib, unet as unet_lib
  theirs = relight_tiny.TINY_UNET
  ours = dataclasses.replace(theirs, context_sets=3)
  assert unet_lib.widens(theirs, ours) and not unet_lib.widens(ours, theirs)
  assert not unet_lib.widens(theirs, dataclasses.replace(ours, head_dim=8))
  old = unet_lib.MultiviewUNet(theirs, rngs=nnx.Rngs(0))
  flat = export_lib.flat(nnx.to_pure_dict(nnx.state(old, nnx.Param)))
  graph, template, rest = nnx.split(nnx.eval_shape(lambda: unet_lib.MultiviewUNet(ours, rngs=nnx.Rngs(1))),
                                    nnx.Param, ...)
  new = nnx.merge(graph, export_lib.unflat(nnx.to_pure_dict(template), unet_lib.widen_conv_in(flat, theirs, ours),
                                           "test"), rest)
  k = jax.random.split(jax.random.key(0), 5)
  c = theirs.latent_channels
  x, cond = jax.random.normal(k[0], (1, 3, 8, 8, c)), jax.random.normal(k[1], (1, 3, 8, 8, c))
  rays = jax.random.normal(k[2], (1, 3, 8, 8, 6))
  ref = jnp.zeros((1, 3, 8, 8, 1)).at[:, 0].set(1.0)
  context = jax.random.normal(k[3], (1, 3, 8, 8, 3 * c))
  want = old(x, cond, rays, ref, jnp.array([0.6]))
  got = new(x, jnp.concatenate([cond, context], -1), rays, ref, jnp.array([0.6]))
  np.testing.assert_allclose(got, want, atol=1e-5)
  assert float(jnp.abs(want).max()) > 0.01


def test_a_records_model_is_read_without_the_active_gin_bindings():
  """export.model_configs: a field an older record lacks takes the class default, not what a
  run's gin binds (cpu64_context.gin binds UNetConfig.context_sets = 3 and fine-tunes an export
  of 0: read under that config, the export looked like a model of 3 and was not widened)."""
  import dataclasses
  import gin
  import relight_tiny
  from relight import export as export_lib
  record = {"unet_config": {k: v for k, v in dataclasses.asdict(relight_tiny.TINY_UNET).items() if k != "context_sets"},
            "vae_config": dataclasses.asdict(relight_tiny.TINY_VAE)}
  with gin.unlock_config():
    gin.bind_parameter("UNetConfig.context_sets", 3)
  try:
    unet_config, _ = export_lib.model_configs(record, "test")
  finally:
    gin.clear_config()
  assert unet_config.context_sets == 0 and unet_config == relight_tiny.TINY_UNET


def _angle_deg(a, b):
  return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def test_a_group_is_looked_up_on_the_hull_of_its_own_masks(tmp_path):
  """view_geometry / scene_lookup with `views` carve the hull of those views' masks only: on a
  sphere the hull's normals of one view come closer to the exact ones as its group grows, the
  whole scene as a group is the scene lookup, and relight.lookup.group_lookups gives each view
  its group's lookup."""
  from eval.errors import InputError
  from nerfcast import data as nerf_data
  views = _sphere_views(12, seed=3)
  images = [np.where(h[..., None], _env(k, d - 2 * np.sum(d * n, -1, keepdims=True) * n), 0.0)
            for k, (_, _, _, h, n, d) in enumerate(views)]
  _write_scene(tmp_path / "s", views, images)
  exact = np.stack([n for (_, _, _, _, n, _) in views])
  errors = []
  for group in ([0, 5], [0, 5, 1, 2], list(range(12))):
    normals, _, hit = lookup.view_geometry(tmp_path / "s", SIZE, views=group)
    k = group.index(5)
    where = _interior(views[5][2] > 0.999) & hit[k]
    errors.append(np.median(_angle_deg(normals[k][where], exact[5][where])))
  assert errors[0] > errors[1] > errors[2], np.round(errors, 2)  # two masks carve a coarse hull
  whole = lookup.view_geometry(tmp_path / "s", SIZE)
  for a, b in zip(whole, lookup.view_geometry(tmp_path / "s", SIZE, views=list(range(12)))):
    np.testing.assert_array_equal(a, b)
  for bad in ([1, 2], [0, 0, 1], [0, 12]):  # no reference, a view twice, out of range
    with pytest.raises(InputError, match="train_views"):
      nerf_data.SceneData(tmp_path / "s", load_test=False, train_views=bad)

  inputs = np.stack(images).astype(np.float32) * 2 - 1
  masks = np.stack([c for (_, _, c, _, _, _) in views]).astype(np.float32)
  scene = lookup.scene_lookup(tmp_path / "s", inputs, masks, 0)
  np.testing.assert_allclose(lookup.group_lookups(tmp_path / "s", inputs, masks, 0, 12), scene, atol=1e-6)
  pairs = lookup.group_lookups(tmp_path / "s", inputs, masks, 0, 2, cache_dir=tmp_path / "c")
  assert len(list((tmp_path / "c").glob("*.npy"))) == 11  # one per group
  np.testing.assert_allclose(pairs[0], scene[0], atol=1e-6)  # the reference as it is
  for v in (3, 7):
    np.testing.assert_allclose(pairs[v], lookup.scene_lookup(tmp_path / "s", inputs[[0, v]], masks[[0, v]], 0,
                                                             views=[0, v])[1], atol=1e-6)
    assert np.abs(pairs[v] - scene[v]).max() > 0.05  # two masks: another hull, another lookup
  with pytest.raises(ValueError, match="views"):
    lookup.scene_lookup(tmp_path / "s", inputs[[1, 2]], masks[[1, 2]], 0, views=[1, 2])


def test_a_model_trained_on_the_lookup_records_it_and_the_cli_conditions_on_it(tiny_dataset, tmp_path, capsys):
  """A tiny run with train.reference_lookup_inputs: each scene is looked up once (its cache
  file), held-out scoring logs the lookup's PSNR beside the baselines, the export records it,
  and relighting a scene with the export conditions on the scene's lookup."""
  import csv
  import json
  import relight_tiny
  from relight import cli, data as data_lib, train
  run = dict(relight_tiny.TINY_RUN, stages=[{"frames": 2, "steps": 2, "lr": relight_tiny.TINY_LR}],
             vae_stage={"steps": 1, "lr": relight_tiny.TINY_LR, "frames": 2})
  out = tmp_path / "run"
  result = train.train(out, dataset=tiny_dataset, num_devices=1, reference_lookup_inputs=True,
                       heldout=tiny_dataset, heldout_every=1, heldout_frames=3, heldout_scenes=2, **run)
  assert result["step"] == 3
  # One file per training scene, one per held-out group (its own hull: 2 scenes, one group each).
  assert len(list((out / "lookup_cache").glob("*.npy"))) == len(data_lib.dataset_scene_paths(tiny_dataset)) + 2
  with (out / "heldout.csv").open() as f:
    rows = list(csv.DictReader(f))
  assert rows and all(np.isfinite(float(r["reference_lookup_psnr"])) for r in rows)
  export = cli.export(out, tmp_path / "export", steps=1, guidance=1.0)
  assert json.loads((export / cli.EXPORT_FILE).read_text())["reference_lookup_inputs"] is True
  model = cli.load_model(export)
  scene = data_lib.dataset_scene_paths(tiny_dataset)[0]
  arrays = data_lib.load_scene_arrays(scene, model.image_size, reference_lookup=True)
  with pytest.raises(ValueError, match="reference lookup"):
    cli.relight_views(model, arrays.inputs, arrays.camera_to_world, arrays.intrinsics, 0, 3, steps=1,
                      guidance=1.0, sampler="ddim", masks=arrays.masks)
  relit = cli.relight_views(model, arrays.inputs, arrays.camera_to_world, arrays.intrinsics, 0, 3, steps=1,
                            guidance=1.0, sampler="ddim", masks=arrays.masks, lookup=arrays.lookup)
  cli.relight_scene(export, scene, tmp_path / "relit", group_size=3, progress=False)
  from eval.scene import load_scene, load_split
  written = load_split(load_scene(tmp_path / "relit"), "train", color_space="srgb").images
  for v, image in relit.items():  # the CLI looked the scene up as the data path does
    np.testing.assert_allclose(written[v], np.clip((image + 1) / 2, 0, 1), atol=1.5 / 255)

  # The same model reading the lookup's parts too (train.lookup_context_inputs): fine-tuned from
  # the export above, widened; the wrong lookups and settings are refused.
  import dataclasses
  from eval.errors import InputError
  wide = dataclasses.replace(run["unet_config"], context_sets=3)
  context_run = dict(run, unet_config=wide, vae_stage=None)
  with pytest.raises(InputError, match="reference_lookup_inputs"):
    train.train(tmp_path / "bad", dataset=tiny_dataset, num_devices=1, lookup_context_inputs=True, **context_run)
  with pytest.raises(InputError, match="context_sets"):
    train.train(tmp_path / "bad", dataset=tiny_dataset, num_devices=1, reference_lookup_inputs=True,
                **dict(context_run, unet_config=run["unet_config"]), lookup_context_inputs=True)
  assert not (tmp_path / "bad").exists()
  out2 = tmp_path / "context_run"
  result = train.train(out2, dataset=tiny_dataset, num_devices=1, reference_lookup_inputs=True,
                       lookup_context_inputs=True, init_from=export, heldout=tiny_dataset, heldout_every=1,
                       heldout_frames=3, heldout_scenes=2, **context_run)
  assert result["step"] == 2
  export2 = cli.export(out2, tmp_path / "export2", steps=1, guidance=1.0)
  model2 = cli.load_model(export2)
  assert model2.unet.config.context_sets == 3 and model2.record["lookup_context_inputs"] is True
  with pytest.raises(ValueError, match="12 lookup channels"):
    cli.relight_views(model2, arrays.inputs, arrays.camera_to_world, arrays.intrinsics, 0, 3, steps=1,
                      guidance=1.0, sampler="ddim", masks=arrays.masks, lookup=arrays.lookup)
  parts = data_lib.load_scene_arrays(scene, model2.image_size, reference_lookup=True, lookup_context=True).lookup
  np.testing.assert_array_equal(parts[..., :3], arrays.lookup)
  relit2 = cli.relight_views(model2, arrays.inputs, arrays.camera_to_world, arrays.intrinsics, 0, 3, steps=1,
                             guidance=1.0, sampler="ddim", masks=arrays.masks, lookup=parts)
  assert all(np.isfinite(x).all() for x in relit2.values())
  cli.relight_scene(export2, scene, tmp_path / "relit2", group_size=3, progress=False)

  # --prior (a reconstruction's renders of the training views, named after the frames): the
  # lookup is guided by them, and the relit views are what relight_views makes of that lookup.
  from eval import imageio
  src = load_scene(scene)
  names = [f.name for f in src.frames_in("train")]
  prior = load_split(src, "train", color_space="srgb").images[..., :3][::-1]  # each view's colours, in another view
  for name, image in zip(names, prior):
    imageio.write_png(tmp_path / "prior" / f"{name}.png", image)
  cli.relight_scene(export2, scene, tmp_path / "relit3", group_size=3, progress=False, prior=tmp_path / "prior")
  guide = data_lib.box_downsample(np.round(prior * 255) / 255, model2.image_size)
  guided = lookup.scene_lookup(scene, arrays.inputs, arrays.masks, 0, context=True, guide_images=guide)
  assert np.abs(guided - parts).max() > 0.02
  relit3 = cli.relight_views(model2, arrays.inputs, arrays.camera_to_world, arrays.intrinsics, 0, 3, steps=1,
                             guidance=1.0, sampler="ddim", masks=arrays.masks, lookup=guided)
  out3 = load_scene(tmp_path / "relit3")
  written = load_split(out3, "train", color_space="srgb").images
  for v, image in relit3.items():
    np.testing.assert_allclose(written[v], np.clip((image + 1) / 2, 0, 1), atol=1.5 / 255)
  assert out3.provenance["relight"]["prior"] == str(tmp_path / "prior")


def test_a_cache_folder_of_someone_elses_files_is_refused(tmp_path, capsys):
  """scene_lookup, `python -m relight.lookup` and the trainer never write lookup files into a folder
  holding files they did not write (InputError / exit 2, the file untouched)."""
  import relight_tiny
  from relight import data as data_lib, train
  from eval.errors import InputError
  ds = relight_tiny.write_toy_dataset(tmp_path / "ds", num_scenes=1, num_train=3, size=16)
  theirs = tmp_path / "theirs"
  theirs.mkdir()
  (theirs / "notes.txt").write_text("mine")
  arrays = data_lib.load_scene_arrays(data_lib.dataset_scene_paths(ds)[0], 16)
  with pytest.raises(InputError, match="theirs"):
    lookup.scene_lookup(data_lib.dataset_scene_paths(ds)[0], arrays.inputs, arrays.masks, 0, cache_dir=theirs)
  assert lookup.main(["--dataset", str(ds), "--image-size", "16", "--cache", str(theirs)]) == 2
  assert "theirs" in capsys.readouterr().err
  with pytest.raises(InputError, match="theirs"):
    train.train(tmp_path / "run", dataset=ds, num_devices=1, reference_lookup_inputs=True, lookup_cache=theirs,
                **relight_tiny.TINY_RUN)
  assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt"] and (theirs / "notes.txt").read_text() == "mine"
  assert not (tmp_path / "run").exists()
  ours = lookup.main(["--dataset", str(ds), "--image-size", "16", "--cache", str(tmp_path / "ours")])
  assert ours == 0 and (tmp_path / "ours" / lookup.CACHE_MARKER).exists()
  assert lookup.main(["--dataset", str(ds), "--image-size", "16", "--cache", str(tmp_path / "ours")]) == 0


def _stripes(n):
  """A matte albedo [..., 3] in longitude stripes of 30 degrees about z (red and cream), of the
  surface point (on a sphere, of its exact normal n [..., 3])."""
  red = np.sin(6.0 * np.arctan2(n[..., 1], n[..., 0]))[..., None] > 0
  return np.where(red, np.array([0.8, 0.25, 0.2]), np.array([0.85, 0.8, 0.6]))


def test_the_albedo_guide_projects_hull_points_into_the_reference_and_keeps_albedo_edges(tmp_path):
  """view_geometry(reference=): each pixel's hull point projected into the reference, where the
  reference sees it, agrees with the exact sphere's; points the reference cannot see (its far
  side) come back NaN, those it faces do not. On a striped matte sphere the 18-degree normal kernel mixes stripes of 30
  degrees; guided by the reference's chromaticity at the seen point (CHROMA_SIGMA) it keeps
  them, and changes nothing where the reference does not see the point."""
  views = _sphere_views(16, seed=2)
  shade = lambda k, n: _stripes(n) * (0.3 + 0.7 * _env(k, n))
  images = [np.where(h[..., None], shade(k, n), 0.0) for k, (_, _, _, h, n, _) in enumerate(views)]
  targets = np.stack([np.where(h[..., None], shade(0, n), 0.0) for (_, _, _, h, n, _) in views])
  _write_scene(tmp_path / "s", views, images)
  normals, directions, hit, pixels = lookup.view_geometry(tmp_path / "s", SIZE, reference=0)
  intr, c2w = views[0][0], views[0][1]
  exact = np.stack([n for (_, _, _, _, n, _) in views])
  seen = np.isfinite(pixels).all(-1)
  facing = np.sum(exact * (c2w[:3, 3] - RADIUS * exact), -1) / np.linalg.norm(c2w[:3, 3] - RADIUS * exact, axis=-1)
  xy, _ = cameras.project_points(intr.matrix(), c2w, (RADIUS * exact).reshape(-1, 3))
  xy = xy.reshape(exact.shape[:3] + (2,))
  inner = np.stack([_interior(v[3]) for v in views]) & hit
  # Near the reference's silhouette the hull's wedges stand up to 0.3 in front of the sphere and
  # hide points it does see (a pixel's points facing it at 0.3-0.7 are seen at 60-80%): the guide
  # is for what the reference faces.
  front, back = inner & (facing > 0.7), inner & (facing < -0.3)
  assert seen[front].mean() > 0.9 and seen[back].mean() < 0.05, (seen[front].mean(), seen[back].mean())
  offset = np.linalg.norm(pixels[front & seen] - xy[front & seen], axis=-1)
  assert np.median(offset) < 1.0 and np.percentile(offset, 90) < 2.0, np.percentile(offset, [50, 90])
  np.testing.assert_array_equal(seen[0], hit[0] & np.isfinite(pixels[0]).all(-1))

  masks = np.stack([c for (_, _, c, _, _, _) in views]).astype(np.float64)
  colors = baselines.color_transfer(np.stack(images), masks, 0)
  plain = lookup.reference_lookup(colors, masks, normals, directions, hit, 0)
  guided = lookup.reference_lookup(colors, masks, normals, directions, hit, 0, reference_pixels=pixels)
  np.testing.assert_array_equal(lookup.reference_lookup(colors, masks, normals, directions, hit, 0,
                                                        reference_pixels=pixels, chroma_sigma=0.0), plain)
  assert np.isfinite(guided).all()
  np.testing.assert_array_equal(guided[0], plain[0])
  np.testing.assert_array_equal(guided[~seen], plain[~seen])
  gains = []
  for v in range(1, len(views)):
    where = _interior(masks[v] > 0.999) & hit[v] & seen[v]
    if where.sum() >= 10:  # views that share enough surface with the reference
      gains.append(_psnr(guided[v], targets[v], where) - _psnr(plain[v], targets[v], where))
  # dB gained on the seen pixels (2026-12-24: median 2.4 over 6 views, the least 0.9)
  assert len(gains) >= 4 and np.median(gains) > 1.0 and min(gains) > 0, np.round(gains, 2)


def test_a_priors_albedo_guide_keeps_albedo_edges_where_the_reference_does_not_see(tmp_path):
  """guide_images (a reconstruction's renders under the reference's light): their chromaticity
  guides both kernels at every pixel. On the striped matte sphere, a prior that has the stripes
  right and the shading wrong (the albedo at half brightness) beats the unguided lookup on every
  view, the points the reference does not see included, and beats the reference-projected guide
  there. A black prior (no chromaticity) or one of a single colour guides nothing into NaN."""
  views = _sphere_views(16, seed=2)
  shade = lambda k, n: _stripes(n) * (0.3 + 0.7 * _env(k, n))
  images = [np.where(h[..., None], shade(k, n), 0.0) for k, (_, _, _, h, n, _) in enumerate(views)]
  targets = np.stack([np.where(h[..., None], shade(0, n), 0.0) for (_, _, _, h, n, _) in views])
  prior = np.stack([np.where(h[..., None], 0.5 * _stripes(n), 0.0) for (_, _, _, h, n, _) in views])
  _write_scene(tmp_path / "s", views, images)
  normals, directions, hit, pixels = lookup.view_geometry(tmp_path / "s", SIZE, reference=0)
  masks = np.stack([c for (_, _, c, _, _, _) in views]).astype(np.float64)
  colors = baselines.color_transfer(np.stack(images), masks, 0)
  plain = lookup.reference_lookup(colors, masks, normals, directions, hit, 0)
  projected = lookup.reference_lookup(colors, masks, normals, directions, hit, 0, reference_pixels=pixels)
  guided = lookup.reference_lookup(colors, masks, normals, directions, hit, 0, reference_pixels=pixels,
                                   guide_images=prior)
  assert np.isfinite(guided).all()
  np.testing.assert_array_equal(guided[0], colors[0])  # the reference comes back as it is
  unseen = ~np.isfinite(pixels).all(-1)
  gains, unseen_gains = [], []
  for v in range(1, len(views)):
    where = _interior(masks[v] > 0.999) & hit[v]
    gains.append(_psnr(guided[v], targets[v], where) - _psnr(plain[v], targets[v], where))
    if (where & unseen[v]).sum() >= 10:
      unseen_gains.append(_psnr(guided[v], targets[v], where & unseen[v])
                          - _psnr(projected[v], targets[v], where & unseen[v]))
  # dB gained on every view's interior, and over the projected guide where the reference does
  # not see (2026-12-24: medians 1.6 and 1.6 over 15 and 14 views; the least 0.3 and 0.3)
  assert np.median(gains) > 1.2 and min(gains) > 0.1, np.round(gains, 2)
  assert len(unseen_gains) >= 8 and np.median(unseen_gains) > 1.2 and min(unseen_gains) > 0.1, np.round(unseen_gains, 2)
  for flat in (np.zeros_like(prior), np.broadcast_to([0.4, 0.4, 0.4], prior.shape)):
    assert np.isfinite(lookup.reference_lookup(colors, masks, normals, directions, hit, 0, guide_images=flat)).all()
  with pytest.raises(ValueError, match="one image per view"):
    lookup.reference_lookup(colors, masks, normals, directions, hit, 0, guide_images=prior[:3])
  broken = prior.copy()
  broken[1, 5, 5, 0] = np.nan
  with pytest.raises(ValueError, match="not finite"):
    lookup.reference_lookup(colors, masks, normals, directions, hit, 0, guide_images=broken)
