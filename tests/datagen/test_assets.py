"""The procedural library, mirror copies, textured materials and glTF import."""
import numpy as np
import pytest

from datagen import assets, cameras, envmaps
from datagen import materials as mat
from eval import cameras as eval_cameras


def _signed_volume(part):
  """Volume of a closed triangle mesh by the divergence theorem: sum of v0 . (v1 x v2) / 6 over
  its faces; negative when the faces are wound inside out (their normals point inwards)."""
  v = part.vertices[part.faces]
  return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6)


@pytest.mark.parametrize("shape", assets.SHAPES)
def test_every_procedural_shape_is_valid_and_normalised(shape):
  a = assets.procedural_asset(4, shape)
  pts = a.points()
  assert np.all(np.isfinite(pts))
  assert np.max(np.linalg.norm(pts, axis=1)) <= 1.0 + 1e-9
  assert np.max(np.linalg.norm(pts, axis=1)) > 0.9
  for p in a.parts:
    if p.sphere is None:
      assert p.faces.max() < len(p.vertices) and len(p.faces) > 10
      assert _signed_volume(p) > 0  # wound outwards


@pytest.mark.parametrize("name", sorted(assets.BUILTIN_ASSETS))
def test_builtin_assets_are_wound_outwards(name):
  for p in assets.builtin_asset(name).parts:
    assert _signed_volume(p) > 0, p.material


def test_library_is_seeded_and_varied():
  a, b = assets.procedural_asset(17), assets.procedural_asset(17)
  assert a.describe() == b.describe()
  kinds = {p.material.kind for s in range(40) for p in assets.procedural_asset(s).parts}
  assert {"diffuse", "plastic", "conductor"} <= kinds
  textured = [s for s in range(40) if any(p.material.texture is not None for p in assets.procedural_asset(s).parts)]
  assert textured


def test_mirror_copy_replaces_every_bsdf():
  a = assets.procedural_asset(2, "composite")
  m = assets.mirror_copy(a)
  assert all(p.material.kind == "mirror" for p in m.parts) and m.material_class == "shiny"
  assert all(np.array_equal(p.points(), q.points()) for p, q in zip(a.parts, m.parts))
  assert mat.to_mitsuba(m.parts[0].material, None)["bsdf"] == {"type": "conductor", "material": "none"}


def test_textured_material_renders_its_texture(renderer):
  texture = np.zeros((16, 16, 3), np.float32)
  texture[:, :8] = [0.9, 0.1, 0.1]
  texture[:, 8:] = [0.1, 0.1, 0.9]
  part = assets.procedural_asset(0, "box").parts[0]
  part = assets.Part(mat.Material("diffuse", texture=texture), vertices=part.vertices, faces=part.faces,
                     uvs=assets._spherical_uvs(part.vertices), smooth=False)  # noqa: SLF001
  intr = cameras.intrinsics_for(cameras.fov_to_fill(3.0), 16)
  out = renderer.render(assets.Asset("tex", [part]), envmaps.constant(1.0), eval_cameras.look_at([2, 2, 1.5], [0, 0, 0]), intr, spp=8)
  inner = out.alpha > 0.99
  reds, blues = out.rgb[inner][:, 0], out.rgb[inner][:, 2]
  assert (reds > 2 * blues).any() and (blues > 2 * reds).any()


def test_glb_with_texture_and_pbr_factors_imports(tmp_path):
  import trimesh
  from PIL import Image
  m = trimesh.creation.box()
  uv = np.random.default_rng(0).random((len(m.vertices), 2))
  image = Image.fromarray(np.full((4, 4, 3), [200, 30, 30], np.uint8))
  material = trimesh.visual.material.PBRMaterial(baseColorTexture=image, metallicFactor=0.9, roughnessFactor=0.1)
  m.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
  path = tmp_path / "box.glb"
  m.export(path)
  (part,) = assets.load_mesh(path).parts
  assert part.material.kind == "principled" and part.material.shiny
  assert part.material.texture is not None and part.uvs is not None
  assert np.allclose(part.material.texture[0, 0], [0.578, 0.012, 0.012], atol=0.01)  # sRGB -> linear


def test_perturbed_normals_are_small_smooth_and_unit():
  a = assets.perturbable(assets.procedural_asset(1, "bumpy"))
  b = assets.perturb_normals(a, np.random.default_rng(0), amplitude_deg=5.0)
  for p, q in zip(a.parts, b.parts):
    assert np.allclose(np.linalg.norm(q.normals, axis=1), 1.0)
    angle = np.degrees(np.arccos(np.clip(np.sum(p.normals * q.normals, 1), -1, 1)))
    assert angle.max() <= 5.0 + 1e-6 and angle.mean() > 0.5
    assert np.array_equal(p.vertices, q.vertices)


def test_every_material_kind_instantiates_in_mitsuba(renderer):
  mi = renderer.mi
  rng = np.random.default_rng(0)
  for name in mat.CONDUCTORS:
    for roughness in (0.0, 0.1):
      mi.load_dict(mat.to_mitsuba(mat.Material("conductor", roughness=roughness, conductor=name), mi))
  for kind in ("diffuse", "plastic", "mirror", "principled"):
    for roughness in (0.0, 0.3):
      mi.load_dict(mat.to_mitsuba(mat.Material(kind, roughness=roughness, texture=mat.procedural_texture(rng, 8)), mi))
