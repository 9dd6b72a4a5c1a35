"""Lighting against independent references: analytic diffuse sphere, a numpy
mirror-sphere reflection lookup (the env-map convention), rotation equivariance,
HDR stability."""
import dataclasses

import numpy as np
import pytest

from datagen import assets, cameras, envmaps
from datagen import materials as mat
from datagen.config import SceneConfig
from datagen.scene_writer import write_scene
from eval import cameras as eval_cameras
from eval import imageio
from eval.scene import load_scene

# module-scoped renders: keep this module on one xdist worker (make test uses --dist loadgroup)
pytestmark = pytest.mark.xdist_group("datagen_lighting")



def _rz(deg):
  a = np.radians(deg)
  m = np.eye(4)
  m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
  return m


def test_diffuse_sphere_under_constant_map_is_albedo_times_radiance(renderer, tmp_path):
  albedo, radiance = np.array([0.2, 0.5, 0.8]), np.array([1.0, 2.0, 0.5])
  env_path = tmp_path / "constant.exr"
  imageio.write_exr(env_path, envmaps.constant(radiance, 16))  # a user map file
  asset = assets.sphere_asset(mat.Material("diffuse", tuple(albedo)))
  cfg = SceneConfig(num_train=2, num_test=1, resolution=24, spp=32, lights=(str(env_path),), augment=False, extra_sets=())
  scene = write_scene(cfg, tmp_path / "scene", renderer=renderer, asset=asset)
  for frame in scene.frames:
    rgb = imageio.read_image(scene.path(frame.aovs["linear"]))
    alpha = imageio.read_image(scene.path(frame.mask))[..., 0]
    inner = alpha > 0.999
    assert inner.sum() > 100
    expected = albedo * radiance
    assert np.allclose(rgb[inner].mean(0), expected, rtol=0.01), rgb[inner].mean(0)
    # per pixel: Monte Carlo noise only scales the product, the colour is exactly albedo * L
    ratio = rgb[inner] / expected
    assert np.all(np.abs(ratio - ratio.mean(-1, keepdims=True)) < 2e-3 * ratio.mean(-1, keepdims=True) + 1e-3)
    assert np.all(np.abs(ratio - 1) < 0.2)
    # background stays black (emitters hidden from camera rays)
    assert np.all(rgb[alpha == 0] == 0)


def _pixel_rays(c2w, intr):
  """(origins, unit directions) [H, W, 3] in float64 of the rays through the pixel centres."""
  rays = eval_cameras.pixel_rays(intr.matrix()[None], c2w[None], intr.height, intr.width)
  return rays["origins"][0].astype(np.float64), rays["directions"][0].astype(np.float64)


def _reflect(d, n):
  """d mirrored about the plane of unit normal n, [..., 3]."""
  return d - 2 * np.sum(d * n, -1, keepdims=True) * n


def _mirror_sphere_reference(env, c2w, intr):
  """Numpy: ray through each pixel centre, unit sphere hit, reflect, envmaps.lookup."""
  o, d = _pixel_rays(c2w, intr)
  b = np.sum(o * d, -1)
  disc = b * b - (np.sum(o * o, -1) - 1.0)
  hit = disc > 0
  t = -b - np.sqrt(np.maximum(disc, 0))
  n = o + t[..., None] * d
  cos = -np.sum(d * n, -1)
  return envmaps.lookup(env, _reflect(d, n)), hit, cos


@pytest.fixture(scope="module")
def mirror_scene(renderer, tmp_path_factory):
  import datagen
  root = tmp_path_factory.mktemp("mirror") / "scene"
  datagen.builtin_scene("mirror_sphere", root, size=32, num_train=2, num_test=1, spp=16, renderer=renderer)
  return load_scene(root)


def test_mirror_sphere_matches_numpy_reflection_lookup(mirror_scene):
  scene = mirror_scene
  assert scene.material_class == "shiny" and scene.lit_alike("train")
  env = envmaps.load_envmap(scene.path(scene.illuminations[scene.reference.illumination]["map"]))
  for frame in scene.frames:
    rgb = imageio.read_image(scene.path(frame.aovs["linear"]))
    ref, hit, cos = _mirror_sphere_reference(env, frame.camera_to_world, frame.intrinsics)
    sel = hit & (cos > 0.5)  # away from the (aliased) silhouette
    err = np.abs(rgb[sel] - ref[sel]).mean() / ref[sel].mean()
    # Negative control: the mirrored azimuth convention (u -> 1 - u) is far off.
    wrong, _, _ = _mirror_sphere_reference(env[:, ::-1], frame.camera_to_world, frame.intrinsics)
    wrong_err = np.abs(rgb[sel] - wrong[sel]).mean() / ref[sel].mean()
    assert err < 0.08, err
    assert wrong_err > 3 * err, (err, wrong_err)


def test_mirror_demo_shows_its_map_reflected_about_the_rendered_normals(renderer, tmp_path):
  """The built-in mirror_demo: every part a perfect mirror, every frame under one map. Where a
  view ray meets the object, the pixel is the map looked up along the ray reflected about the
  rendered shading normal (most reflected rays leave the object; those that meet it again show
  the other part, so the median is compared). Negative control: the unreflected ray."""
  import datagen
  scene = load_scene(datagen.builtin_scene("mirror_demo", tmp_path / "m", size=32, num_train=2, num_test=1,
                                           spp=16, renderer=renderer).root)
  assert scene.material_class == "shiny" and scene.lit_alike("train") and len(scene.illuminations) == 1
  assert all(p["material"]["kind"] == "mirror" for p in scene.provenance["asset"]["parts"])
  env = envmaps.load_envmap(scene.path(scene.illuminations[scene.reference.illumination]["map"]))
  for frame in scene.frames:
    rgb = imageio.read_image(scene.path(frame.aovs["linear"]))[..., :3]
    n = imageio.read_image(scene.path(frame.aovs["normal"]))[..., :3]
    _, d = _pixel_rays(frame.camera_to_world, frame.intrinsics)
    hit = np.linalg.norm(n, axis=-1) > 0.5
    cos = -np.sum(d * n, -1)
    # The normals face the camera (the AOV is the outward normal: the torus was once wound inside out).
    assert np.mean(cos[hit] > 0) > 0.97, np.mean(cos[hit] > 0)
    sel = hit & (cos > 0.5)
    rel = lambda ref: np.median(np.abs(rgb[sel] - ref[sel]).mean(-1) / (ref[sel].mean(-1) + 1e-3))
    err, wrong = rel(envmaps.lookup(env, _reflect(d, n))), rel(envmaps.lookup(env, d))
    assert sel.sum() > 50 and err < 0.1, err
    assert wrong > 3 * err, (err, wrong)


def test_envmap_rotation_equals_inverse_rotation_of_object_and_camera(renderer):
  """Rotating the map by phi about +Z == rotating object and camera by -phi."""
  asset = assets.procedural_asset(11, "composite", material_kinds=("diffuse",))
  # smooth but azimuthally asymmetric, differently per channel (low Monte Carlo noise)
  d = envmaps.texel_directions(32)  # 64 columns: 90 degrees = 16 columns, exact
  axes = np.array([[1.0, 0.2, 0.3], [-0.3, 1.0, 0.1], [0.2, -0.8, 0.5]])
  env = (1.0 + 0.8 * d @ (axes / np.linalg.norm(axes, axis=1, keepdims=True)).T).astype(np.float32)
  phi = 90.0
  intr = cameras.intrinsics_for(cameras.fov_to_fill(3.0), 32)
  c2w = eval_cameras.look_at([2.0, -1.5, 1.3], [0, 0, 0])
  a = renderer.render(asset, envmaps.rotate_azimuth(env, phi), c2w, intr, spp=64, seed=1)
  b = renderer.render(asset.transformed(_rz(-phi)), env, _rz(-phi) @ c2w, intr, spp=64, seed=1)
  # negative control: the opposite rotation of the map (a sign error) does not match
  wrong = renderer.render(asset, envmaps.rotate_azimuth(env, -phi), c2w, intr, spp=64, seed=1)
  assert np.allclose(a.alpha, b.alpha, atol=0.15) and abs(a.alpha.mean() - b.alpha.mean()) < 0.01
  def pooled(x):  # 2x2 box: averages Monte Carlo noise, keeps the lighting's structure
    return x.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3))
  scale = a.rgb.mean()
  err = np.abs(pooled(a.rgb) - pooled(b.rgb)).mean() / scale
  wrong_err = np.abs(pooled(a.rgb) - pooled(wrong.rgb)).mean() / scale
  print(f"rotation: err {err:.4f}, wrong-sign err {wrong_err:.4f}")
  assert err < 0.06, err
  assert wrong_err > 4 * err, (err, wrong_err)


def test_rotate_azimuth_matches_lookup_of_rotated_directions():
  rng = np.random.default_rng(0)
  env = envmaps.studio(rng, 16)
  rotated = envmaps.rotate_azimuth(env, 45.0)  # 32 columns: 4 columns, exact
  d = envmaps.texel_directions(16)
  back = d @ _rz(-45.0)[:3, :3].T  # new(d) = old(Rz(-phi) d)
  assert np.allclose(rotated, envmaps.lookup(env, back), atol=1e-5)


def test_uv_direction_round_trip_and_layout():
  rng = np.random.default_rng(1)
  d = rng.normal(size=(100, 3))
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  u, v = envmaps.direction_to_uv(d)
  assert np.allclose(envmaps.uv_to_direction(u, v), d, atol=1e-9)
  # documented layout: centre column looks along +X, u = 0.75 along -Y, row 0 = zenith
  assert np.allclose(envmaps.uv_to_direction(0.5, 0.5), [1, 0, 0], atol=1e-12)
  assert np.allclose(envmaps.uv_to_direction(0.75, 0.5), [0, -1, 0], atol=1e-12)
  assert np.allclose(envmaps.uv_to_direction(0.3, 0.0), [0, 0, 1], atol=1e-12)
  assert np.isclose(envmaps.solid_angles(8, 16).sum() * 16, 4 * np.pi)


def test_hdr_sun_1e5_gives_finite_images_and_pngs(renderer, tmp_path):
  cfg = SceneConfig(asset="procedural:5:bumpy", num_train=2, num_test=1, resolution=16, spp=8, lights=("sunsky",),
                    sun_to_sky=1e5, env_height=32, extra_sets=("relit_gt",))
  scene = write_scene(cfg, tmp_path / "sun", seed=2, renderer=renderer)
  env = envmaps.load_envmap(scene.path(scene.illuminations["light_000"]["map"]))
  sky = np.median(env[: env.shape[0] // 2].mean(-1))
  assert env.max() / sky > 1e4
  for frame in scene.frames:
    lin = imageio.read_image(scene.path(frame.aovs["linear"]))
    png = imageio.read_image(scene.path(frame.image))
    assert np.all(np.isfinite(lin)) and np.all(np.isfinite(png))
    assert png.min() >= 0 and png.max() <= 1 and png.max() > 0


def test_sunsky_sun_is_where_asked():
  env = envmaps.sunsky(np.random.default_rng(0), 32, elevation_deg=40.0, azimuth_deg=120.0, sun_to_sky=1e3)
  r, c = np.unravel_index(np.argmax(env.mean(-1)), env.shape[:2])
  d = envmaps.uv_to_direction((c + 0.5) / env.shape[1], (r + 0.5) / env.shape[0])
  assert np.degrees(np.arccos(d @ envmaps.sun_direction(40.0, 120.0))) < 6.0
  assert np.all(env[env.shape[0] // 2:] < 1.0)  # ground fill is dim


def test_mirror_at_grazing_angles_is_finite(renderer):
  """A mirror slab seen almost edge-on, and the mirror sphere's silhouette."""
  slab = assets.Asset("slab", [assets.Part(mat.mirror(), vertices=np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]]),
                                           faces=np.array([[0, 1, 2], [0, 2, 3]]), smooth=False)])
  env = envmaps.sunsky(np.random.default_rng(1), 16, sun_to_sky=1e5, elevation_deg=1.0)
  intr = cameras.intrinsics_for(60.0, 16)
  for elevation in (0.5, 2.0):
    eye = 3.0 * np.array([np.cos(np.radians(elevation)), 0.0, np.sin(np.radians(elevation))])
    out = renderer.render(slab, env, eval_cameras.look_at(eye, [0, 0, 0]), intr, spp=8, seed=0)
    for arr in (out.rgb, out.alpha, out.depth, out.normal):
      assert np.all(np.isfinite(arr))
    assert out.alpha.max() > 0


def test_in_place_envmap_swap_equals_a_fresh_scene(renderer):
  """The renderer swaps map texels into its last scene; the images must be those of a new scene."""
  rng = np.random.default_rng(8)
  asset = assets.procedural_asset(2, "torus")
  maps = [envmaps.studio(rng, 16), envmaps.low_key(rng, 16)]
  intr = cameras.intrinsics_for(cameras.fov_to_fill(3.0), 16)
  c2w = eval_cameras.look_at([2.0, 1.0, 1.5], [0, 0, 0])
  renderer.render(asset, maps[0], c2w, intr, spp=4, seed=2)
  scene = renderer._last_scene[2]  # noqa: SLF001
  swapped = renderer.render(asset, maps[1], c2w, intr, spp=4, seed=2)
  assert renderer._last_scene[2] is scene  # noqa: SLF001  (the swap path was taken)
  renderer._last_scene = None  # noqa: SLF001
  fresh = renderer.render(asset, maps[1], c2w, intr, spp=4, seed=2)
  assert np.array_equal(swapped.rgb, fresh.rgb) and np.array_equal(swapped.alpha, fresh.alpha)
  other = renderer.render(asset, maps[0], c2w, intr, spp=4, seed=2)
  assert not np.array_equal(other.rgb, fresh.rgb)
