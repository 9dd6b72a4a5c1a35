"""Materials: a small renderer-neutral description and its Mitsuba BSDF dict.

kinds: diffuse | plastic (glossy, `roughness` 0 = smooth coat) | conductor
(`roughness` 0 = smooth metal) | mirror (100% reflecting perfect conductor) |
principled (glTF metallic-roughness). `albedo` is linear RGB; `texture` an
optional [H, W, 3] linear albedo image (needs mesh UVs).
"""
from __future__ import annotations

import dataclasses

import numpy as np

KINDS = ("diffuse", "plastic", "conductor", "mirror", "principled")
# Roughness (GGX alpha) below which a glossy surface counts as shiny.
SHINY_ROUGHNESS = 0.2
CONDUCTORS = ("Au", "Ag", "Al", "Cu", "Cr", "W")  # ones whose IOR data ships with mitsuba


@dataclasses.dataclass
class Material:
  kind: str = "diffuse"
  albedo: tuple[float, float, float] = (0.6, 0.6, 0.6)
  roughness: float = 0.5
  metallic: float = 0.0
  conductor: str = "Al"
  texture: np.ndarray | None = dataclasses.field(default=None, repr=False)

  def __post_init__(self):
    if self.kind not in KINDS:
      raise ValueError(f"material kind must be one of {KINDS}, got {self.kind!r}")
    albedo = np.asarray(self.albedo, np.float64)
    if albedo.shape != (3,) or not np.all(np.isfinite(albedo)) or np.any(albedo < 0) or np.any(albedo > 1):
      raise ValueError(f"material albedo must be 3 floats in [0, 1], got {self.albedo}")
    if not (np.isfinite(self.roughness) and 0 <= self.roughness <= 1):
      raise ValueError(f"material roughness must be in [0, 1], got {self.roughness}")

  @property
  def shiny(self) -> bool:
    if self.kind == "mirror":
      return True
    if self.kind in ("plastic", "conductor"):
      return self.roughness < SHINY_ROUGHNESS
    if self.kind == "principled":
      return self.metallic > 0.5 and self.roughness < SHINY_ROUGHNESS
    return False

  def describe(self) -> dict:
    d = {"kind": self.kind, "albedo": [round(float(x), 6) for x in self.albedo],
         "roughness": round(float(self.roughness), 6)}
    if self.kind == "conductor":
      d["conductor"] = self.conductor
    if self.kind == "principled":
      d["metallic"] = round(float(self.metallic), 6)
    if self.texture is not None:
      d["texture"] = list(self.texture.shape)
    return d


MIRROR = Material(kind="mirror", albedo=(1.0, 1.0, 1.0), roughness=0.0)


def mirror() -> Material:
  return dataclasses.replace(MIRROR)


def material_class(materials) -> str:
  """The scene format's class: "shiny" if any material is, else "standard"."""
  return "shiny" if any(m.shiny for m in materials) else "standard"


def random_material(rng, kinds=("diffuse", "plastic", "conductor", "textured")) -> Material:
  """A random material: diffuse, glossy plastic over a roughness sweep, rough or
  smooth conductors, or a diffuse/plastic with a procedural albedo texture."""
  kind = kinds[int(rng.integers(len(kinds)))]
  albedo = tuple(float(x) for x in 0.05 + 0.85 * rng.random(3))
  if kind == "diffuse":
    return Material("diffuse", albedo)
  if kind == "plastic":
    return Material("plastic", albedo, roughness=float(rng.choice([0.0, 0.05, 0.1, 0.2, 0.35, 0.5])))
  if kind == "conductor":
    return Material("conductor", (1.0, 1.0, 1.0), roughness=float(rng.choice([0.0, 0.02, 0.08, 0.15, 0.3])),
                    conductor=str(rng.choice(CONDUCTORS)))
  if kind == "textured":
    return Material(str(rng.choice(["diffuse", "plastic"])), albedo, roughness=float(rng.choice([0.05, 0.3])),
                    texture=procedural_texture(rng))
  raise ValueError(f"unknown random material kind {kind!r}")


def procedural_texture(rng, size: int = 64) -> np.ndarray:
  """Stripes, checks or smooth noise in two random colours, [size, size, 3] in [0, 1]."""
  u, v = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size)
  pattern = int(rng.integers(3))
  freq = int(rng.integers(2, 9))
  if pattern == 0:
    t = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (u + 0.3 * v))
  elif pattern == 1:
    t = ((np.floor(u * freq) + np.floor(v * freq)) % 2).astype(np.float64)
  else:
    t = np.zeros_like(u)
    for _ in range(4):
      k = rng.integers(1, 6, 2)
      t += np.sin(2 * np.pi * (k[0] * u + k[1] * v) + rng.uniform(0, 2 * np.pi))
    t = 0.5 + 0.5 * np.tanh(t)
  a, b = 0.05 + 0.9 * rng.random(3), 0.05 + 0.9 * rng.random(3)
  return (a * t[..., None] + b * (1 - t[..., None])).astype(np.float32)


def to_mitsuba(material: Material, mi) -> dict:
  """The Mitsuba BSDF dict (twosided where the BSDF is one-sided)."""
  if material.texture is not None:
    reflectance = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(material.texture, np.float32)),
                   "raw": True, "filter_type": "bilinear"}
  else:
    reflectance = {"type": "rgb", "value": [float(x) for x in material.albedo]}
  k = material.kind
  if k == "diffuse":
    bsdf = {"type": "diffuse", "reflectance": reflectance}
  elif k == "plastic":
    if material.roughness <= 0.0:
      bsdf = {"type": "plastic", "diffuse_reflectance": reflectance}
    else:
      bsdf = {"type": "roughplastic", "distribution": "ggx", "alpha": float(material.roughness),
              "diffuse_reflectance": reflectance}
  elif k == "conductor":
    if material.roughness <= 0.0:
      bsdf = {"type": "conductor", "material": material.conductor}
    else:
      bsdf = {"type": "roughconductor", "material": material.conductor, "distribution": "ggx",
              "alpha": float(material.roughness)}
  elif k == "mirror":
    # "none": a perfectly reflecting conductor (reflectance 1 at every angle).
    bsdf = {"type": "conductor", "material": "none"}
  else:
    bsdf = {"type": "principled", "base_color": reflectance, "metallic": float(material.metallic),
            "roughness": float(max(material.roughness, 1e-3))}
  return {"type": "twosided", "bsdf": bsdf} if k != "principled" else bsdf
