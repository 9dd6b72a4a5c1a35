"""Scene format: round trip, array loading, and every bad-input case named in the issue."""
import json
import shutil

import numpy as np
import pytest

from eval import imageio, scene as scene_lib, toy_scene
from eval.errors import InputError


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
  root = tmp_path_factory.mktemp("toy")
  toy_scene.write_toy_scene(root, num_train=4, num_test=2, size=16)
  return root


@pytest.fixture
def scene_copy(toy_root, tmp_path):
  dst = tmp_path / "scene"
  shutil.copytree(toy_root, dst)
  return dst


def _edit(root, fn):
  path = root / "scene.json"
  data = json.loads(path.read_text())
  fn(data)
  path.write_text(json.dumps(data))


def test_roundtrip_and_arrays(toy_root):
  scene = scene_lib.load_scene(toy_root, require_test=True)
  assert [f.name for f in scene.frames_in("train")] == [f"train_{k:03d}" for k in range(4)]
  assert scene.reference.name == "train_000" and scene.reference_index == 0
  train = scene_lib.load_split(scene, "train")
  assert train.images.shape == (4, 16, 16, 3) and train.images.dtype == np.float32
  assert train.masks.shape == (4, 16, 16)
  # Independent check of the sRGB->linear load: decode the PNG by hand.
  raw = imageio.read_image(toy_root / "images" / "train_000.png")[..., :3]
  ref = np.where(raw <= 0.04045, raw / 12.92, ((raw + 0.055) / 1.055) ** 2.4)
  np.testing.assert_allclose(train.images[0], ref, atol=1e-6)
  srgb = scene_lib.load_split(scene, "train", color_space="srgb")
  np.testing.assert_allclose(srgb.images[0], raw, atol=1e-6)
  # Compositing over a background colour with the mask.
  comp = scene_lib.load_split(scene, "test", background=(1.0, 0.0, 0.0))
  m = comp.masks[..., None]
  plain = scene_lib.load_split(scene, "test")
  np.testing.assert_allclose(comp.images, plain.images * m + np.array([1, 0, 0]) * (1 - m), atol=1e-6)
  # Saving what we loaded reproduces the file's content.
  again = scene_lib.scene_from_dict(scene.to_dict(), toy_root)
  assert again.to_dict() == scene.to_dict()
  assert scene.lit_alike("test") and not scene.lit_alike("train")


def test_masks_match_an_independent_pinhole_projection(toy_root):
  """The sphere (radius .5 at the origin) projects to a disc centred on the principal
  point with radius f r / sqrt(d^2 - r^2): checked with a hand-written projection."""
  scene = scene_lib.load_scene(toy_root)
  train = scene_lib.load_split(scene, "train")
  for k in range(len(train.names)):
    c2w, kmat, mask = train.camera_to_world[k].astype(np.float64), train.intrinsics[k], train.masks[k]
    p_cam = c2w[:3, :3].T @ (np.zeros(3) - c2w[:3, 3])
    assert p_cam[2] < 0  # in front of an OpenGL camera
    u = kmat[0, 0] * p_cam[0] / -p_cam[2] + kmat[0, 2]
    v = -kmat[1, 1] * p_cam[1] / -p_cam[2] + kmat[1, 2]
    jj, ii = np.nonzero(mask > 0.5)
    assert abs((ii + 0.5).mean() - u) < 0.3 and abs((jj + 0.5).mean() - v) < 0.3
    dist = np.linalg.norm(c2w[:3, 3])
    radius_px = kmat[0, 0] * 0.5 / np.sqrt(dist ** 2 - 0.25)
    assert abs(len(ii) / (np.pi * radius_px ** 2) - 1) < 0.15


def test_missing_image(scene_copy):
  (scene_copy / "images" / "train_001.png").unlink()
  with pytest.raises(InputError, match=r"train_001\.png: .*does not exist"):
    scene_lib.load_scene(scene_copy)


def test_corrupt_image(scene_copy):
  (scene_copy / "images" / "train_002.png").write_bytes(b"\x89PNG garbage")
  with pytest.raises(InputError, match=r"train_002\.png"):
    scene_lib.load_scene(scene_copy)


def test_image_size_not_matching_intrinsics(scene_copy):
  imageio.write_png(scene_copy / "images" / "train_001.png", np.zeros((12, 16, 3)))
  with pytest.raises(InputError, match=r"train_001\.png: image is 16x12 but .*16x16"):
    scene_lib.load_scene(scene_copy)


def test_nan_pose(scene_copy):
  _edit(scene_copy, lambda d: d["frames"][1]["camera_to_world"][0].__setitem__(0, float("nan")))
  with pytest.raises(InputError, match=r"scene\.json \(frame 1\): .*NaN"):
    scene_lib.load_scene(scene_copy)


def test_non_orthonormal_rotation(scene_copy):
  def skew(d):
    d["frames"][2]["camera_to_world"][0][1] += 0.05
  _edit(scene_copy, skew)
  with pytest.raises(InputError, match=r"frame 2\): .*not orthonormal"):
    scene_lib.load_scene(scene_copy)


def test_missing_mask(scene_copy):
  (scene_copy / "masks" / "train_003.png").unlink()
  with pytest.raises(InputError, match=r"train_003\.png: mask of frame 'train_003' does not exist"):
    scene_lib.load_scene(scene_copy)


def test_mask_of_another_size(scene_copy):
  imageio.write_png(scene_copy / "masks" / "test_000.png", np.ones((8, 8, 1)))
  with pytest.raises(InputError, match=r"test_000\.png: mask is 8x8 but its image is 16x16"):
    scene_lib.load_scene(scene_copy)


def test_no_reference(scene_copy):
  _edit(scene_copy, lambda d: [f.__setitem__("is_reference", False) for f in d["frames"]])
  with pytest.raises(InputError, match="no reference frame"):
    scene_lib.load_scene(scene_copy)


def test_two_references(scene_copy):
  _edit(scene_copy, lambda d: d["frames"][2].__setitem__("is_reference", True))
  with pytest.raises(InputError, match="2 reference frames"):
    scene_lib.load_scene(scene_copy)


def test_zero_test_frames(scene_copy):
  _edit(scene_copy, lambda d: d.__setitem__("frames", [f for f in d["frames"] if f["split"] == "train"]))
  with pytest.raises(InputError, match="zero test frames"):
    scene_lib.load_scene(scene_copy, require_test=True)
  scene = scene_lib.load_scene(scene_copy)  # fine for training-only use
  with pytest.raises(InputError, match="zero test frames"):
    scene_lib.load_split(scene, "test")


def test_unknown_schema_version(scene_copy):
  _edit(scene_copy, lambda d: d.__setitem__("version", 99))
  with pytest.raises(InputError, match=r"scene\.json: unknown schema version 99"):
    scene_lib.load_scene(scene_copy)


def test_unparseable_json(scene_copy):
  (scene_copy / "scene.json").write_text("{not json")
  with pytest.raises(InputError, match=r"scene\.json: cannot parse"):
    scene_lib.load_scene(scene_copy)


def test_save_refuses_invalid_scene_and_keeps_old_file(scene_copy):
  scene = scene_lib.load_scene(scene_copy)
  before = (scene_copy / "scene.json").read_text()
  for f in scene.frames:
    f.is_reference = False
  with pytest.raises(InputError, match="no reference"):
    scene_lib.save_scene(scene)
  assert (scene_copy / "scene.json").read_text() == before
  assert not [p for p in scene_copy.iterdir() if ".tmp" in p.name]
