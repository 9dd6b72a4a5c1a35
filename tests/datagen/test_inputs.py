"""Bad input gets a clear error (InputError naming the file and the problem);
degenerate and non-manifold meshes are repaired with a warning."""
import numpy as np
import pytest

from datagen import assets, envmaps
from datagen.config import SceneConfig
from datagen.scene_writer import COMPLETE_MARKER, write_scene
from eval import cameras as eval_cameras
from eval.errors import InputError
from eval.scene import load_scene


def _write_obj(path, verts, faces):
  lines = [f"v {x} {y} {z}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
  path.write_text("\n".join(lines) + "\n")
  return path


def _write_raw_exr(path, pixels):
  """EXR with arbitrary (even NaN) texels, bypassing eval.imageio's finite check."""
  import OpenImageIO as oiio
  out = oiio.ImageOutput.create(str(path))
  out.open(str(path), oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, oiio.FLOAT))
  out.write_image(np.ascontiguousarray(pixels, np.float32))
  out.close()
  return path


TETRA_V = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
TETRA_F = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]


def test_obj_loads_normalised_to_unit_sphere(tmp_path):
  asset = assets.load_mesh(_write_obj(tmp_path / "t.obj", [(x * 5 + 3, y * 5, z * 5) for x, y, z in TETRA_V], TETRA_F))
  pts = asset.points()
  assert np.isclose(np.max(np.linalg.norm(pts, axis=1)), 1.0)
  assert np.allclose(0.5 * (pts.min(0) + pts.max(0)), 0.0, atol=1e-12)
  assert asset.parts[0].smooth


def test_ply_and_stl_through_trimesh(tmp_path):
  import trimesh
  m = trimesh.creation.torus(1.0, 0.3) if hasattr(trimesh.creation, "torus") else trimesh.creation.icosphere(2)
  for suffix in (".ply", ".stl"):
    path = tmp_path / f"m{suffix}"
    m.export(path)
    asset = assets.load_mesh(path)
    assert len(asset.parts[0].faces) > 0.9 * len(m.faces)


def test_missing_empty_and_unreadable_meshes_raise_input_error(tmp_path):
  with pytest.raises(InputError, match="does not exist"):
    assets.load_mesh(tmp_path / "nope.obj")
  empty = tmp_path / "empty.obj"
  empty.write_text("# nothing here\n")
  with pytest.raises(InputError, match="empty") as e:
    assets.load_mesh(empty)
  assert str(empty) in str(e.value)
  garbage = tmp_path / "bad.ply"
  garbage.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999\n\x00\x01garbage")
  with pytest.raises(InputError) as e:
    assets.load_mesh(garbage)
  assert str(garbage) in str(e.value)
  glb = tmp_path / "bad.glb"
  glb.write_bytes(b"glTF\x02\x00\x00\x00junk")
  with pytest.raises(InputError):
    assets.load_mesh(glb)


def test_nan_vertices_rejected(tmp_path):
  verts = [(0, 0, 0), (1, 0, 0), (float("nan"), 1, 0), (0, 0, 1)]
  with pytest.raises(InputError, match="NaN"):
    assets.load_mesh(_write_obj(tmp_path / "nan.obj", verts, TETRA_F))


def test_degenerate_faces_dropped_with_warning_and_render(tmp_path, renderer):
  verts = TETRA_V + [(0.5, 0.5, 0.5)]
  faces = TETRA_F + [(0, 0, 1), (0, 1, 1), (1, 2, 2)] + [(0, 1, 0)]
  # plus a zero-area sliver: three collinear vertices
  verts += [(0, 0, 0), (0.5, 0, 0), (1.0, 0, 0)]
  faces += [(5, 6, 7)]
  with pytest.warns(UserWarning, match="degenerate"):
    asset = assets.load_mesh(_write_obj(tmp_path / "deg.obj", verts, faces))
  assert len(asset.parts[0].faces) == 4
  from datagen import cameras
  intr = cameras.intrinsics_for(cameras.fov_to_fill(3.0), 16)
  out = renderer.render(asset, envmaps.constant(1.0), eval_cameras.look_at([2, 2, 1], [0, 0, 0]), intr, spp=4)
  assert np.all(np.isfinite(out.rgb)) and out.alpha.sum() > 5


def test_non_manifold_mesh_repaired_with_warning(tmp_path):
  # a fin: a third triangle on the tetrahedron's edge (0, 1)
  verts = TETRA_V + [(0.5, -1.0, 0.2)]
  faces = TETRA_F + [(0, 1, 4)]
  with pytest.warns(UserWarning, match="non-manifold"):
    asset = assets.load_mesh(_write_obj(tmp_path / "fin.obj", verts, faces))
  assert not asset.parts[0].smooth  # shaded flat: no smooth normals across the fin


def test_zero_length_vertex_normals_are_safe():
  v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5.0]])  # vertex 3 unused by any face
  n = assets.vertex_normals(v, np.array([[0, 1, 2]]))
  assert np.all(np.isfinite(n)) and np.allclose(np.linalg.norm(n, axis=1), 1.0)


@pytest.mark.parametrize("bad,what", [(np.nan, "NaN"), (-1.0, "negative"), (np.inf, "infinite")])
def test_envmap_with_bad_texels_raises_input_error(tmp_path, bad, what):
  env = np.ones((8, 16, 3), np.float32)
  env[3, 5, 1] = bad
  path = _write_raw_exr(tmp_path / f"bad_{what}.exr", env)
  with pytest.raises(InputError, match=what) as e:
    envmaps.load_envmap(path)
  assert str(path) in str(e.value) and "row 3, column 5" in str(e.value)
  with pytest.raises(InputError, match=what):
    envmaps.validate(env, "array")


def test_negative_texels_clamped_only_when_asked_and_nan_still_refused():
  env = np.ones((8, 16, 3), np.float32)
  env[2, 3, 0], env[5, 7, 2] = -149.0, -0.5
  with pytest.warns(UserWarning, match=r"resampled\.exr: clamped 2 negative texel\(s\) \(down to -149\)"):
    out = envmaps.validate(env, "resampled.exr", clamp_negative=True)
  want = env.copy()
  want[want < 0] = 0.0
  np.testing.assert_array_equal(out, want)
  with pytest.raises(InputError, match="negative"):
    envmaps.validate(env, "resampled.exr")
  env[1, 1, 1] = np.nan
  with pytest.raises(InputError, match="NaN"):
    envmaps.validate(env, "resampled.exr", clamp_negative=True)


def test_black_or_missing_envmap_rejected(tmp_path):
  with pytest.raises(InputError, match="black"):
    envmaps.validate(np.zeros((4, 8, 3)), "black")
  with pytest.raises(InputError, match="does not exist"):
    envmaps.load_envmap(tmp_path / "none.exr")
  with pytest.raises(InputError, match="neither"):
    write_scene(SceneConfig(lights=(str(tmp_path / "none.exr"),), num_train=1, num_test=0, resolution=8, spp=1),
                tmp_path / "s")


def test_camera_inside_object_rejected(tmp_path):
  from datagen import cameras
  with pytest.raises(InputError, match="inside the object"):
    cameras.check_outside(eval_cameras.look_at([0.3, 0.2, 0.1], [0, 0, 0]))
  with pytest.raises(InputError, match="inside the object"):
    write_scene(SceneConfig(camera_distance=0.8, num_train=1, num_test=0, resolution=8, spp=1), tmp_path / "s")
  assert not (tmp_path / "s").exists()  # nothing half-written


def test_bad_config_values_rejected():
  with pytest.raises(ValueError, match="extra_sets"):
    SceneConfig(extra_sets=("bogus",))
  with pytest.raises(ValueError):
    SceneConfig(num_train=0)


def test_a_scene_never_replaces_someone_elses_folder(tmp_path, renderer):
  cfg = SceneConfig(asset="sphere", num_train=1, num_test=0, resolution=8, spp=1, extra_sets=())
  mine = tmp_path / "mine"
  mine.mkdir()
  (mine / "thesis.tex").write_text("years of work")
  with pytest.raises(InputError, match="--overwrite") as err:
    write_scene(cfg, mine, renderer=renderer)
  assert err.value.path == str(mine) and sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
  notes = tmp_path / "notes.txt"
  notes.write_text("keep")
  with pytest.raises(InputError, match="not a folder"):
    write_scene(cfg, notes, renderer=renderer, overwrite=True)
  assert notes.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["mine", "notes.txt"]
  # A finished scene of ours is replaced by a rerun; someone's folder only with overwrite.
  out = tmp_path / "scene"
  write_scene(cfg, out, seed=1, renderer=renderer)
  assert (out / COMPLETE_MARKER).is_file()
  write_scene(cfg, out, seed=2, renderer=renderer)
  assert load_scene(out).provenance["seed"] == 2
  write_scene(cfg, mine, renderer=renderer, overwrite=True)
  assert not (mine / "thesis.tex").exists() and load_scene(mine).frames


def test_a_material_that_fails_to_convert_is_refused_not_greyed(tmp_path):
  from types import SimpleNamespace

  class BrokenMaterial:
    def to_pbr(self):
      raise KeyError("Kd")

  geom = SimpleNamespace(visual=SimpleNamespace(material=BrokenMaterial(), kind="texture"))
  with pytest.raises(InputError, match=r"chair\.obj.*KeyError") as err:
    assets._material_from_trimesh(geom, tmp_path / "chair.obj")  # noqa: SLF001
  assert err.value.path == str(tmp_path / "chair.obj")
