"""Geometry: saved poses/intrinsics + mesh vertices agree with the rendered masks;
the mask matches an independent numpy rasterisation; camera conversion."""
import numpy as np
import pytest

from datagen import assets, cameras
from datagen.config import SceneConfig
from datagen.scene_writer import write_scene
from eval import cameras as eval_cameras
from eval import imageio
from eval.scene import load_scene

from datagen_raster_reference import project, raster_coverage

# module-scoped renders: keep this module on one xdist worker (make test uses --dist loadgroup)
pytestmark = pytest.mark.xdist_group("datagen_geometry")



@pytest.fixture(scope="module")
def knot_scene(renderer, tmp_path_factory):
  cfg = SceneConfig(name="geom", asset="procedural:3:composite", num_train=3, num_test=1, resolution=64, spp=16,
                    lights=("studio",), extra_sets=(), env_height=32)
  root = tmp_path_factory.mktemp("geom") / "scene"
  write_scene(cfg, root, seed=5, renderer=renderer)
  return load_scene(root), assets.resolve(cfg.asset)


def test_vertices_project_inside_mask_and_mask_matches_rasterisation(knot_scene):
  scene, asset = knot_scene
  assert all(p.sphere is None for p in asset.parts)
  verts = np.concatenate([p.vertices for p in asset.parts])
  offsets = np.cumsum([0] + [len(p.vertices) for p in asset.parts])
  faces = np.concatenate([p.faces + o for p, o in zip(asset.parts, offsets)])
  for frame in scene.frames:
    mask = imageio.read_image(scene.path(frame.mask))[..., 0]
    uv = project(verts, frame.camera_to_world, frame.intrinsics)
    ij = np.floor(uv).astype(int)
    h, w = mask.shape
    inside_image = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    assert inside_image.all(), "object must fill the frame without being cut"
    hit = mask[ij[:, 1], ij[:, 0]] > 0
    assert hit.mean() >= 0.99, f"{frame.name}: only {hit.mean():.3%} of vertices inside the mask"
    raster = raster_coverage(verts, faces, frame.camera_to_world, frame.intrinsics) > 0.5
    rendered = mask > 0.5
    iou = (raster & rendered).sum() / (raster | rendered).sum()
    assert iou >= 0.95, f"{frame.name}: mask IoU with numpy rasterisation {iou:.3f}"
    assert rendered.sum() > 0.1 * h * w


def test_mask_iou_fails_for_wrong_pose(knot_scene):
  """Negative control: the same check with a slightly rotated pose fails."""
  scene, asset = knot_scene
  verts = np.concatenate([p.vertices for p in asset.parts])
  offsets = np.cumsum([0] + [len(p.vertices) for p in asset.parts])
  faces = np.concatenate([p.faces + o for p, o in zip(asset.parts, offsets)])
  frame = scene.frames[0]
  mask = imageio.read_image(scene.path(frame.mask))[..., 0] > 0.5
  a = np.radians(8.0)
  rz = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
  raster = raster_coverage(verts, faces, rz @ frame.camera_to_world, frame.intrinsics) > 0.5
  assert (raster & mask).sum() / (raster | mask).sum() < 0.9


def test_depth_aov_matches_geometry(knot_scene):
  scene, asset = knot_scene
  frame = scene.frames[0]
  depth = imageio.read_image(scene.path(frame.aovs["depth"]))[..., 0]
  mask = imageio.read_image(scene.path(frame.mask))[..., 0]
  dist = np.linalg.norm(frame.camera_to_world[:3, 3])
  inner = mask > 0.99
  # all of the object lies within the unit sphere around the origin
  assert np.all(depth[inner] > dist - 1.0 - 1e-3) and np.all(depth[inner] < dist + 1.0)
  normal = imageio.read_image(scene.path(frame.aovs["normal"]))
  assert np.allclose(np.linalg.norm(normal[inner], axis=-1), 1.0, atol=2e-2)
  assert np.all(depth[mask == 0] == 0)


def test_opengl_mitsuba_conversion_is_a_rotation_flipping_x_and_z():
  rng = np.random.default_rng(0)
  c2w = cameras.sample_poses(rng, 5, 3.0)
  mts = cameras.opengl_to_mitsuba(c2w)
  assert np.allclose(cameras.mitsuba_to_opengl(mts), c2w)
  for m, g in zip(mts, c2w):
    assert eval_cameras.pose_problem(m) is None
    # Mitsuba looks down its +z, OpenGL down -z: same world viewing direction
    assert np.allclose(m[:3, 2], -g[:3, 2]) and np.allclose(m[:3, 1], g[:3, 1]) and np.allclose(m[:3, 0], -g[:3, 0])
    assert np.allclose(g[:3, 2], g[:3, 3] / np.linalg.norm(g[:3, 3]))  # looks at the origin


def test_fov_fills_frame():
  fov = cameras.fov_to_fill(3.0, 1.0, 0.9)
  intr = cameras.intrinsics_for(fov, 100)
  c2w = eval_cameras.look_at([3.0, 0, 0], [0, 0, 0])
  # tangent points of the unit sphere seen from distance 3 span 90% of the width
  tangent = np.array([1 / 3, np.sqrt(8 / 9), 0.0])  # |p| = 1 and (p - eye) . p = 0
  u = project(tangent[None], c2w, intr)[0, 0]
  assert abs(abs(u - 50) - 45) < 1e-6
