"""Objects to render: user meshes (anything trimesh reads), a seeded procedural
library, analytic spheres, and the "perfect mirror" copy of any of them.

Every asset is normalised to the unit bounding sphere (centre at the origin,
all vertices within radius 1; see `normalise`). Meshes are cleaned on load:
non-finite vertices are an error, degenerate and duplicate faces are dropped
with a warning, and a non-manifold mesh (an edge shared by more than two
faces) is repaired by shading it flat (smooth vertex normals are ill-defined
there) with a warning.
"""
from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from datagen import materials as mat
from eval.errors import InputError

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


@dataclasses.dataclass
class Part:
  """One shape: a triangle mesh (vertices [V, 3], faces [F, 3]) or an analytic sphere."""
  material: mat.Material
  vertices: np.ndarray | None = None
  faces: np.ndarray | None = None
  uvs: np.ndarray | None = None          # [V, 2] or None
  smooth: bool = True                    # use (area-weighted) vertex normals
  normals: np.ndarray | None = None      # [V, 3] explicit shading normals (overrides smooth)
  sphere: tuple[tuple[float, float, float], float] | None = None  # (centre, radius)

  def points(self) -> np.ndarray:
    """Vertices, or for a sphere a dense sample of its surface [N, 3]."""
    if self.sphere is None:
      return self.vertices
    centre, radius = self.sphere
    import trimesh  # noqa: PLC0415
    return np.asarray(trimesh.creation.icosphere(3, radius).vertices) + np.asarray(centre)

  def transformed(self, matrix: np.ndarray) -> Part:
    """The part under a similarity transform [4, 4]."""
    m = np.asarray(matrix, np.float64)
    if self.sphere is not None:
      centre, radius = self.sphere
      scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
      return dataclasses.replace(self, sphere=(tuple(m[:3, :3] @ np.asarray(centre) + m[:3, 3]), radius * scale))
    normals = None
    if self.normals is not None:
      normals = self.normals @ np.linalg.inv(m[:3, :3])  # (M^-T n) for row vectors
      normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return dataclasses.replace(self, vertices=self.vertices @ m[:3, :3].T + m[:3, 3], normals=normals)

  def as_mesh(self, subdivisions: int = 5) -> Part:
    """A triangle-mesh version (spheres become icospheres)."""
    if self.sphere is None:
      return self
    import trimesh  # noqa: PLC0415
    centre, radius = self.sphere
    ico = trimesh.creation.icosphere(subdivisions, radius)
    return dataclasses.replace(self, vertices=np.asarray(ico.vertices) + np.asarray(centre),
                               faces=np.asarray(ico.faces), sphere=None, smooth=True, uvs=None)


@dataclasses.dataclass
class Asset:
  name: str
  parts: list[Part]
  source: str = "procedural"

  @property
  def material_class(self) -> str:
    return mat.material_class(p.material for p in self.parts)

  def points(self) -> np.ndarray:
    return np.concatenate([p.points() for p in self.parts])

  def transformed(self, matrix) -> Asset:
    return dataclasses.replace(self, parts=[p.transformed(matrix) for p in self.parts])

  def describe(self) -> dict:
    return {"name": self.name, "source": self.source, "material_class": self.material_class,
            "parts": [{"shape": "sphere" if p.sphere else f"mesh[{len(p.faces)} faces]",
                       "material": p.material.describe()} for p in self.parts]}


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
  """Area-weighted unit vertex normals [V, 3] (a vertex of zero total area gets +Z)."""
  v, f = np.asarray(vertices, np.float64), np.asarray(faces)
  face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 area
  n = np.zeros_like(v)
  for k in range(3):
    np.add.at(n, f[:, k], face_n)
  length = np.linalg.norm(n, axis=1, keepdims=True)
  return np.where(length > 1e-20, n / np.maximum(length, 1e-30), np.array([0.0, 0.0, 1.0]))


def unmerged(part: Part) -> Part:
  """A flat-shaded part with one vertex per face corner (so each face keeps its normal)."""
  v, f = part.vertices[part.faces].reshape(-1, 3), np.arange(3 * len(part.faces)).reshape(-1, 3)
  face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
  face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-30)
  uvs = None if part.uvs is None else part.uvs[part.faces].reshape(-1, 2)
  return dataclasses.replace(part, vertices=v, faces=f, uvs=uvs, normals=np.repeat(face_n, 3, 0), smooth=True)


def perturbable(asset: Asset) -> Asset:
  """The asset as meshes with explicit shading normals (spheres tessellated,
  flat parts unmerged), so perturb_normals keeps its vertex layout."""
  parts = []
  for part in asset.parts:
    p = part.as_mesh()
    p = unmerged(p) if not p.smooth else p
    if p.normals is None:
      p = dataclasses.replace(p, normals=vertex_normals(p.vertices, p.faces))
    parts.append(p)
  return dataclasses.replace(asset, parts=parts)


def perturb_normals(asset: Asset, rng, amplitude_deg: float = 5.0, frequency: float = 2.0, terms: int = 4) -> Asset:
  """The asset with a small, smooth random perturbation of its shading normals.

  n' = normalize(n + tan(amplitude) * g(x)), g a sum of `terms` random
  sinusoids of the position with spatial frequency ~`frequency` cycles per
  unit, projected onto the tangent plane and scaled to unit peak size: it
  mimics the slight highlight warps of the relighting model. Geometry (and so
  masks and depth) is unchanged. Analytic spheres become fine meshes.
  """
  ks = rng.normal(size=(terms, 3)) * frequency * 2 * np.pi
  phases = rng.uniform(0, 2 * np.pi, (terms, 3))
  dirs = rng.normal(size=(terms, 3))
  scale = np.tan(np.radians(amplitude_deg))
  parts = []
  for p in perturbable(asset).parts:
    n = p.normals
    g = sum(np.sin(p.vertices @ ks[t][:, None] + phases[t]) * dirs[t] for t in range(terms)) / np.sqrt(terms)
    g = g - np.sum(g * n, axis=1, keepdims=True) * n
    peak = max(float(np.max(np.linalg.norm(g, axis=1))), 1e-12)
    n2 = n + scale * g / peak
    parts.append(dataclasses.replace(p, normals=n2 / np.linalg.norm(n2, axis=1, keepdims=True), smooth=True))
  return dataclasses.replace(asset, parts=parts)


def mirror_copy(asset: Asset) -> Asset:
  """The same geometry with every BSDF a 100% reflecting conductor."""
  return Asset(name=f"{asset.name}_mirror", source=asset.source,
               parts=[dataclasses.replace(p, material=mat.mirror()) for p in asset.parts])


def normalise(asset: Asset, radius: float = 1.0) -> Asset:
  """Centres the asset's bounding box at the origin and scales it into the sphere of `radius`."""
  pts = asset.points()
  centre = 0.5 * (pts.min(0) + pts.max(0))
  extent = float(np.max(np.linalg.norm(pts - centre, axis=1)))
  if not np.isfinite(extent) or extent <= 1e-12:
    raise InputError(asset.source, "mesh has zero extent (all vertices coincide)")
  m = np.eye(4)
  m[:3, :3] *= radius / extent
  m[:3, 3] = -centre * radius / extent
  return asset.transformed(m)


# ----------------------------------------------------------------------------- cleaning


def clean_part(vertices, faces, where, uvs=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool]:
  """Validates and cleans one triangle mesh. Returns (vertices, faces, uvs, smooth)."""
  v = np.asarray(vertices, np.float64)
  f = np.asarray(faces)
  if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.size == 0:
    raise InputError(where, "mesh is empty (no vertices or no faces)")
  if f.ndim != 2 or f.shape[1] != 3:
    raise InputError(where, f"faces must be triangles [F, 3], got shape {f.shape}")
  if not np.all(np.isfinite(v)):
    raise InputError(where, f"mesh has {int((~np.isfinite(v)).any(1).sum())} vertices with NaN or infinite coordinates")
  f = f.astype(np.int64)
  if f.min() < 0 or f.max() >= len(v):
    raise InputError(where, f"face indices out of range [0, {len(v)})")
  area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
  scale = float(np.max(np.ptp(v, axis=0)))
  degenerate = (area2 <= 1e-12 * max(scale, 1e-30) ** 2) | (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
  if degenerate.any():
    warnings.warn(f"{where}: dropped {int(degenerate.sum())} degenerate (zero-area) faces", stacklevel=3)
    f = f[~degenerate]
  _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
  if len(first) < len(f):
    warnings.warn(f"{where}: dropped {len(f) - len(first)} duplicate faces", stacklevel=3)
    f = f[np.sort(first)]
  if len(f) == 0:
    raise InputError(where, "mesh has no faces with non-zero area")
  edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
  _, counts = np.unique(edges, axis=0, return_counts=True)
  smooth = True
  if np.any(counts > 2):
    warnings.warn(f"{where}: mesh is non-manifold ({int(np.sum(counts > 2))} edges shared by more than two faces);"
                  " repaired by shading it flat (no smooth vertex normals)", stacklevel=3)
    smooth = False
  used = np.unique(f)
  remap = np.full(len(v), -1, np.int64)
  remap[used] = np.arange(len(used))
  uvs = None if uvs is None else np.asarray(uvs, np.float64)[used]
  return v[used], remap[f], uvs, smooth


def load_mesh(path, normalise_to: float | None = 1.0) -> Asset:
  """Reads any mesh trimesh reads (obj, ply, glb/gltf with materials, stl, off).

  Materials: glTF PBR (base colour factor/texture, metallic, roughness) and OBJ
  MTL (via trimesh's PBR conversion) map to `principled`; meshes without one
  get a grey diffuse. Raises InputError for missing, unreadable or empty files.
  """
  import trimesh  # noqa: PLC0415
  path = Path(path)
  if not path.exists():
    raise InputError(path, "mesh file does not exist")
  try:
    loaded = trimesh.load(str(path), force="scene", process=False)
  except Exception as e:  # noqa: BLE001  (trimesh raises many types for bad files)
    raise InputError(path, f"cannot read mesh ({type(e).__name__}: {e})") from None
  geoms = []
  try:
    for node in loaded.graph.nodes_geometry:
      transform, geom_name = loaded.graph[node]
      geom = loaded.geometry[geom_name]
      if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
        geoms.append((geom, np.asarray(transform, np.float64)))
  except Exception as e:  # noqa: BLE001
    raise InputError(path, f"cannot read mesh scene graph ({type(e).__name__}: {e})") from None
  if not geoms:
    raise InputError(path, "mesh is empty (no triangles)")
  parts = []
  for k, (geom, transform) in enumerate(geoms):
    v = np.asarray(geom.vertices, np.float64) @ transform[:3, :3].T + transform[:3, 3]
    uvs = getattr(geom.visual, "uv", None) if getattr(geom.visual, "kind", None) == "texture" else None
    where = f"{path} (part {k})" if len(geoms) > 1 else path
    material = _material_from_trimesh(geom, where)
    if material.texture is not None and uvs is None:
      material = dataclasses.replace(material, texture=None)
    v, f, uvs, smooth = clean_part(v, geom.faces, where, uvs)
    parts.append(Part(material=material, vertices=v, faces=f, uvs=uvs, smooth=smooth))
  asset = Asset(name=path.stem, parts=parts, source=str(path))
  return normalise(asset, normalise_to) if normalise_to else asset


def _material_from_trimesh(geom, where) -> mat.Material:
  visual = geom.visual
  material = getattr(visual, "material", None)
  if material is None:
    if getattr(visual, "kind", None) == "vertex":
      colours = np.asarray(visual.vertex_colors, np.float64)[:, :3] / 255.0
      return mat.Material("diffuse", tuple(np.clip(colours.mean(0), 0, 1)))
    return mat.Material("diffuse", (0.6, 0.6, 0.6))
  try:
    pbr = material.to_pbr() if hasattr(material, "to_pbr") else material
  except Exception as e:  # noqa: BLE001  (trimesh raises many types for bad materials)
    # A grey stand-in would silently render another object than the user's.
    raise InputError(where, f"cannot convert the mesh's material to PBR ({type(e).__name__}: {e})") from None
  factor = getattr(pbr, "baseColorFactor", None)
  base = np.asarray(factor if factor is not None else [255, 255, 255, 255], np.float64)[:3]
  base = base / 255.0 if base.max() > 1.0 else base
  texture = None
  image = getattr(pbr, "baseColorTexture", None)
  if image is not None:
    from eval.imageio import srgb_to_linear  # noqa: PLC0415
    texture = srgb_to_linear(np.asarray(image.convert("RGB"), np.float32) / 255.0) * base.astype(np.float32)
  metallic = float(getattr(pbr, "metallicFactor", None) or 0.0)
  roughness = getattr(pbr, "roughnessFactor", None)
  roughness = 0.5 if roughness is None else float(roughness)
  return mat.Material("principled", tuple(np.clip(base, 0, 1)), roughness=float(np.clip(roughness, 0, 1)),
                      metallic=float(np.clip(metallic, 0, 1)), texture=texture)


# ----------------------------------------------------------------------------- procedural library

SHAPES = ("sphere", "box", "cylinder", "cone", "capsule", "torus", "knot", "bumpy", "superellipsoid", "composite")


def _spherical_uvs(v: np.ndarray) -> np.ndarray:
  d = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
  return np.stack([0.5 + np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi), np.arccos(np.clip(d[:, 2], -1, 1)) / np.pi], 1)


def _tube(curve: np.ndarray, radius: float, sides: int = 12) -> tuple[np.ndarray, np.ndarray]:
  """A closed tube of `radius` around a closed curve [N, 3]."""
  n = len(curve)
  tangent = np.roll(curve, -1, 0) - np.roll(curve, 1, 0)
  tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
  ref = np.where(np.abs(tangent[:, 2:3]) < 0.9, [[0, 0, 1.0]], [[1.0, 0, 0]])
  normal = np.cross(tangent, ref)
  normal /= np.linalg.norm(normal, axis=1, keepdims=True)
  binormal = np.cross(tangent, normal)
  ang = 2 * np.pi * np.arange(sides) / sides
  verts = curve[:, None] + radius * (np.cos(ang)[None, :, None] * normal[:, None] + np.sin(ang)[None, :, None] * binormal[:, None])
  i, j = np.meshgrid(np.arange(n), np.arange(sides), indexing="ij")
  a, b = i * sides + j, ((i + 1) % n) * sides + j
  c, d = ((i + 1) % n) * sides + (j + 1) % sides, i * sides + (j + 1) % sides
  # Wound counter-clockwise seen from outside, so the face (and vertex) normals point out of the tube.
  faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
  return verts.reshape(-1, 3), faces


def _shape_mesh(shape: str, rng) -> tuple[np.ndarray, np.ndarray, bool]:
  """(vertices, faces, smooth) of one procedural primitive around the origin."""
  import trimesh  # noqa: PLC0415
  if shape == "box":
    m = trimesh.creation.box(extents=0.6 + rng.random(3))
    return np.asarray(m.vertices), np.asarray(m.faces), False
  if shape == "cylinder":
    m = trimesh.creation.cylinder(radius=rng.uniform(0.3, 0.6), height=rng.uniform(0.6, 1.6), sections=48)
    return np.asarray(m.vertices), np.asarray(m.faces), False
  if shape == "cone":
    m = trimesh.creation.cone(radius=rng.uniform(0.4, 0.7), height=rng.uniform(0.8, 1.5), sections=48)
    return np.asarray(m.vertices), np.asarray(m.faces), False
  if shape == "capsule":
    m = trimesh.creation.capsule(height=rng.uniform(0.4, 1.2), radius=rng.uniform(0.25, 0.5), count=[24, 24])
    return np.asarray(m.vertices), np.asarray(m.faces), True
  if shape == "torus":
    major = 0.6
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    v, f = _tube(np.stack([major * np.cos(t), major * np.sin(t), 0 * t], 1), rng.uniform(0.15, 0.35), 24)
    return v, f, True
  if shape == "knot":
    p, q = [(2, 3), (3, 2), (2, 5), (3, 4)][int(rng.integers(4))]
    t = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    r = np.cos(q * t) + 2
    v, f = _tube(np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], 1) / 3.0, rng.uniform(0.08, 0.14), 12)
    return v, f, True
  if shape in ("sphere", "bumpy", "superellipsoid"):
    m = trimesh.creation.icosphere(4, 1.0)
    v = np.asarray(m.vertices)
    if shape == "bumpy":
      disp = np.zeros(len(v))
      for _ in range(int(rng.integers(3, 7))):
        k = rng.normal(size=3) * rng.uniform(2, 6)
        disp += rng.uniform(0.03, 0.1) * np.sin(v @ k + rng.uniform(0, 2 * np.pi))
      v = v * (1 + disp)[:, None]
    elif shape == "superellipsoid":
      e = rng.uniform(0.4, 1.6, 3)
      v = np.sign(v) * np.abs(v) ** e[None] * (0.5 + rng.random(3))[None]
    return v, np.asarray(m.faces), True
  raise ValueError(f"unknown procedural shape {shape!r}; choose from {SHAPES}")


def procedural_asset(seed: int, shape: str | None = None, material_kinds=None) -> Asset:
  """Object number `seed` of the procedural library (deterministic in seed)."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0B7EC7]))
  shape = SHAPES[int(rng.integers(len(SHAPES)))] if shape is None else shape
  kinds = material_kinds or ("diffuse", "plastic", "conductor", "textured")
  parts = []
  if shape == "composite":
    for _ in range(int(rng.integers(2, 5))):
      sub = SHAPES[int(rng.integers(len(SHAPES) - 1))]
      parts.append(_procedural_part(sub, rng, kinds, offset=rng.normal(size=3) * 0.5, scale=rng.uniform(0.35, 0.7)))
  else:
    parts.append(_procedural_part(shape, rng, kinds))
  asset = Asset(name=f"proc{int(seed):05d}_{shape}", parts=parts, source=f"procedural:{int(seed)}")
  return normalise(asset)


def _procedural_part(shape: str, rng, kinds, offset=(0.0, 0.0, 0.0), scale: float = 1.0) -> Part:
  material = mat.random_material(rng, kinds)
  if shape == "sphere" and material.texture is None:
    return Part(material=material, sphere=(tuple(float(x) for x in offset), float(scale)))
  v, f, smooth = _shape_mesh(shape, rng)
  rot = _random_rotation(rng)
  v = (v @ rot.T) * scale + np.asarray(offset)
  v, f, _, smooth_ok = clean_part(v, f, f"procedural {shape}")
  return Part(material=material, vertices=v, faces=f, uvs=_spherical_uvs(v - np.asarray(offset)),
              smooth=smooth and smooth_ok)


def _random_rotation(rng) -> np.ndarray:
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q *= np.sign(np.diag(r))
  return q if np.linalg.det(q) > 0 else -q


def sphere_asset(material: mat.Material, radius: float = 1.0, name: str = "sphere") -> Asset:
  """An analytic sphere at the origin."""
  return Asset(name=name, parts=[Part(material=material, sphere=((0.0, 0.0, 0.0), float(radius)))], source="analytic")


def shiny_demo_asset() -> Asset:
  """A glossy red bumpy blob with a smooth gold torus around it (fixed, no seed)."""
  return _demo_asset("shiny_demo", mat.Material("plastic", (0.6, 0.08, 0.05), roughness=0.05),
                     mat.Material("conductor", (1, 1, 1), roughness=0.02, conductor="Au"))


def diffuse_demo_asset() -> Asset:
  """The shiny demo's shapes in matte paint: a red blob and a yellow torus (fixed, no seed)."""
  return _demo_asset("diffuse_demo", mat.Material("diffuse", (0.6, 0.08, 0.05)),
                     mat.Material("diffuse", (0.75, 0.55, 0.1)))


def _demo_asset(name: str, blob_material: mat.Material, torus_material: mat.Material) -> Asset:
  rng = np.random.default_rng(20250101)
  blob_v, blob_f, _ = _shape_mesh("bumpy", rng)
  torus_v, torus_f, _ = _shape_mesh("torus", rng)
  tilt = np.radians(25.0)
  rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
  parts = [
      Part(blob_material, vertices=blob_v * 0.62, faces=blob_f),
      Part(torus_material, vertices=torus_v @ rot.T * 1.05, faces=torus_f),
  ]
  return normalise(Asset(name, parts, source=f"builtin:{name}"))


def gold_knot_asset() -> Asset:
  """A rough gold torus knot (fixed, no seed): one glossy metal whose loops reflect each other."""
  v, f, _ = _shape_mesh("knot", np.random.default_rng(1))
  return normalise(Asset("gold_knot", [Part(mat.Material("conductor", (1, 1, 1), roughness=0.25, conductor="Au"),
                                            vertices=v, faces=f)], source="builtin:gold_knot"))


BUILTIN_ASSETS = {"shiny_demo": shiny_demo_asset, "diffuse_demo": diffuse_demo_asset, "gold_knot": gold_knot_asset}


def builtin_asset(name: str) -> Asset:
  """The object of a built-in scene (datagen.builtins), spec "builtin:<name>"."""
  if name not in BUILTIN_ASSETS:
    raise InputError(f"builtin:{name}", f"unknown built-in asset; choose from {sorted(BUILTIN_ASSETS)}")
  return BUILTIN_ASSETS[name]()


def resolve(spec: str, seed: int = 0) -> Asset:
  """An asset from a spec string: "procedural[:<index>[:<shape>]]", "builtin:<name>", "sphere",
  "mirror_sphere" or a mesh path."""
  if spec.startswith("procedural"):
    bits = spec.split(":")
    index = int(bits[1]) if len(bits) > 1 and bits[1] else seed
    return procedural_asset(index, bits[2] if len(bits) > 2 else None)
  if spec.startswith("builtin:"):
    return builtin_asset(spec.split(":", 1)[1])
  if spec == "sphere":
    return sphere_asset(mat.Material("diffuse", (0.7, 0.7, 0.7)))
  if spec == "mirror_sphere":
    return sphere_asset(mat.mirror(), name="mirror_sphere")
  return load_mesh(spec)
