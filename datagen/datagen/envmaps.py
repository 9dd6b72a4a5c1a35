"""Environment maps: equirectangular arrays in OUR world frame (+Z up).

Convention (the one of every `lights/<id>.exr` datagen writes; Blender's):
  an [H, W, 3] linear-RGB array; row v in [0, 1) top to bottom is the polar
  angle theta = pi * v from +Z (row 0 = zenith); column u in [0, 1) maps to the
  azimuth phi = pi - 2 pi u measured from +X towards +Y, so the centre column
  (u = 0.5) looks along +X and u = 0.75 along -Y. Texel (r, c) has its centre at
  u = (c + 0.5) / W, v = (r + 0.5) / H.
  direction(theta, phi) = (sin theta cos phi, sin theta sin phi, cos theta).

`lookup` is the numpy reference of what the renderer shows; the tests check
Mitsuba against it (see render.ENVMAP_TO_WORLD for the Mitsuba side).

Procedural maps (studio, overcast, low-key, sun + sky) and the augmentation
(azimuthal rotation, exposure, white balance) are pure numpy apart from the
sky, which is baked from Mitsuba's `sunsky` emitter.
"""
from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from eval import imageio
from eval.errors import InputError

DEFAULT_HEIGHT = 64


# ----------------------------------------------------------------------------- coordinates


def texel_directions(height: int, width: int | None = None) -> np.ndarray:
  """Unit directions [H, W, 3] (float64) of the texel centres."""
  width = 2 * height if width is None else width
  u = (np.arange(width) + 0.5) / width
  v = (np.arange(height) + 0.5) / height
  uu, vv = np.meshgrid(u, v)
  return uv_to_direction(uu, vv)


def uv_to_direction(u, v) -> np.ndarray:
  """[...] u, v in [0, 1) -> unit directions [..., 3]."""
  theta = np.pi * np.asarray(v, np.float64)
  phi = np.pi - 2.0 * np.pi * np.asarray(u, np.float64)
  return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def direction_to_uv(d) -> tuple[np.ndarray, np.ndarray]:
  """Directions [..., 3] (any length > 0) -> (u, v) in [0, 1)."""
  d = np.asarray(d, np.float64)
  d = d / np.linalg.norm(d, axis=-1, keepdims=True)
  theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
  phi = np.arctan2(d[..., 1], d[..., 0])
  u = np.mod((np.pi - phi) / (2.0 * np.pi), 1.0)
  return u, theta / np.pi


def lookup(envmap: np.ndarray, d) -> np.ndarray:
  """Bilinear lookup of radiance [..., 3] along directions d [..., 3].

  Wraps in u, clamps in v (as Mitsuba's envmap does).
  """
  env = np.asarray(envmap, np.float64)
  h, w = env.shape[:2]
  u, v = direction_to_uv(d)
  x = u * w - 0.5
  y = np.clip(v * h - 0.5, 0.0, h - 1.0)
  x0 = np.floor(x).astype(np.int64)
  y0 = np.floor(y).astype(np.int64)
  fx, fy = (x - x0)[..., None], (y - y0)[..., None]
  y1 = np.minimum(y0 + 1, h - 1)
  x0w, x1w = np.mod(x0, w), np.mod(x0 + 1, w)
  top = env[y0, x0w] * (1 - fx) + env[y0, x1w] * fx
  bottom = env[y1, x0w] * (1 - fx) + env[y1, x1w] * fx
  return top * (1 - fy) + bottom * fy


def solid_angles(height: int, width: int) -> np.ndarray:
  """Solid angle [H, 1] of each texel row (sums to 4 pi over the map)."""
  edges = np.pi * np.arange(height + 1) / height
  return ((np.cos(edges[:-1]) - np.cos(edges[1:])) * 2.0 * np.pi / width)[:, None]


def mean_radiance(envmap: np.ndarray, upper_only: bool = False) -> float:
  """Solid-angle weighted mean luminance-ish (RGB mean) radiance."""
  env = np.asarray(envmap, np.float64)
  h, w = env.shape[:2]
  weights = np.broadcast_to(solid_angles(h, w), (h, w)).copy()
  if upper_only:
    weights[h // 2:] = 0.0
  return float(np.sum(env.mean(-1) * weights) / np.sum(weights))


# ----------------------------------------------------------------------------- validation and files


def validate(envmap, where="<envmap>", *, clamp_negative: bool = False) -> np.ndarray:
  """Returns a float32 [H, W, 3] map or raises InputError naming `where`.

  Rejects NaN, infinite and negative texels (naming the first one), wrong
  shapes and all-zero maps; 1- and 4-channel maps become RGB.
  clamp_negative: set negative texels to 0 instead of refusing them, with a
    warning naming `where`, the count and the most negative value. For maps
    whose resampling rang below zero (some Poly Haven maps of @pmndrs/assets go
    down to -149 next to the sun); NaN and infinite texels are still refused.
  """
  env = np.asarray(envmap)
  if env.ndim == 2:
    env = env[..., None]
  if env.ndim != 3 or env.shape[0] < 2 or env.shape[1] < 2:
    raise InputError(where, f"environment map must be [H, W, C] with H, W >= 2, got shape {env.shape}")
  if env.shape[-1] == 1:
    env = np.repeat(env, 3, -1)
  elif env.shape[-1] == 4:
    env = env[..., :3]
  elif env.shape[-1] != 3:
    raise InputError(where, f"environment map must have 1, 3 or 4 channels, got {env.shape[-1]}")
  env = env.astype(np.float64)
  for bad, what in ((np.isnan(env), "NaN"), (np.isinf(env), "infinite")):
    if np.any(bad):
      r, c, _ = np.argwhere(bad)[0]
      raise InputError(where, f"environment map has {int(bad.any(-1).sum())} {what} texel(s), first at row {r}, column {c}")
  if clamp_negative and np.any(env < 0):
    count, lowest = int((env < 0).any(-1).sum()), float(env.min())
    warnings.warn(f"{where}: clamped {count} negative texel(s) (down to {lowest:.4g}) to 0", stacklevel=2)
    env = np.maximum(env, 0.0)
  for bad, what in ((env < 0, "negative"),):
    if np.any(bad):
      r, c, _ = np.argwhere(bad)[0]
      raise InputError(where, f"environment map has {int(bad.any(-1).sum())} {what} texel(s), first at row {r}, column {c}")
  if not np.any(env > 0):
    raise InputError(where, "environment map is black everywhere (nothing would be lit)")
  if np.max(env) > 3.0e38:
    raise InputError(where, "environment map texels overflow float32")
  if env.shape[1] != 2 * env.shape[0]:
    warnings.warn(f"{where}: environment map is {env.shape[1]}x{env.shape[0]}, not 2:1; treating it as equirectangular anyway", stacklevel=2)
  return env.astype(np.float32)


# The first bytes of the linear HDR formats: a file named .exr/.hdr must hold that
# format (OpenImageIO reads by content, so a renamed 8-bit PNG would load as a dim "HDR" map).
HDR_SIGNATURES = {".exr": (b"\x76\x2f\x31\x01",), ".hdr": (b"#?RADIANCE", b"#?RGBE")}


def load_envmap(path) -> np.ndarray:
  """Reads an equirectangular EXR/HDR (any format OpenImageIO reads) and validates it."""
  path = Path(path)
  if not path.exists():
    raise InputError(path, "environment map file does not exist")
  signatures = HDR_SIGNATURES.get(path.suffix.lower())
  if signatures:
    with open(path, "rb") as f:
      head = f.read(16)
    if not head.startswith(signatures):
      raise InputError(path, f"not a {path.suffix.lower()[1:].upper()} file (its content is another format, "
                             "e.g. a renamed 8-bit image); environment maps must be linear HDR")
  return validate(imageio.read_image(path), path)


def save_envmap(path, envmap) -> None:
  """Writes the map as (atomic, byte-deterministic) EXR; float32 texels where half would overflow."""
  from datagen import files  # noqa: PLC0415
  files.write_exr(path, validate(envmap, path))


# ----------------------------------------------------------------------------- procedural maps


def constant(radiance, height: int = 8) -> np.ndarray:
  """A uniform map of RGB radiance `radiance` (a float or 3 floats)."""
  rgb = np.broadcast_to(np.asarray(radiance, np.float32), (3,))
  return np.broadcast_to(rgb, (height, 2 * height, 3)).astype(np.float32).copy()


def _lobe(dirs: np.ndarray, centre: np.ndarray, size_rad: float) -> np.ndarray:
  """A smooth blob exp((cos - 1) / size^2) around `centre` ([H, W])."""
  cos = np.clip(dirs @ (centre / np.linalg.norm(centre)), -1.0, 1.0)
  return np.exp((cos - 1.0) / max(size_rad, 1e-3) ** 2)


def _random_direction(rng, min_z: float = -1.0, max_z: float = 1.0) -> np.ndarray:
  z = rng.uniform(min_z, max_z)
  phi = rng.uniform(0, 2 * np.pi)
  r = np.sqrt(max(0.0, 1 - z * z))
  return np.array([r * np.cos(phi), r * np.sin(phi), z])


def _ground(dirs: np.ndarray, sky_mean: float, albedo) -> np.ndarray:
  """Ground fill below the horizon, softened over a few degrees."""
  below = 1.0 / (1.0 + np.exp(dirs[..., 2] / 0.03))
  return below[..., None] * sky_mean * np.asarray(albedo, np.float64)


def studio(rng, height: int = DEFAULT_HEIGHT, num_lights: int | None = None) -> np.ndarray:
  """Several area-light blobs of varied colour, size and intensity on a dim backdrop."""
  dirs = texel_directions(height)
  n = int(rng.integers(2, 6)) if num_lights is None else num_lights
  env = np.zeros(dirs.shape, np.float64) + rng.uniform(0.02, 0.1) * (0.8 + 0.4 * rng.random(3))
  for _ in range(n):
    centre = _random_direction(rng, -0.2, 1.0)
    size = rng.uniform(0.08, 0.5)
    colour = 0.4 + 0.6 * rng.random(3)
    intensity = 10 ** rng.uniform(0.3, 1.7) * (0.3 / size) ** 2 * 0.1
    env += _lobe(dirs, centre, size)[..., None] * colour * intensity
  return (env / max(mean_radiance(env), 1e-12)).astype(np.float32)


def overcast(rng, height: int = DEFAULT_HEIGHT) -> np.ndarray:
  """CIE overcast sky, L(theta) ~ (1 + 2 cos theta) / 3, with a tinted ground."""
  dirs = texel_directions(height)
  z = dirs[..., 2]
  tint = 0.85 + 0.3 * rng.random(3)
  sky = ((1 + 2 * np.clip(z, 0, 1)) / 3)[..., None] * tint * (z > 0)[..., None]
  ground_albedo = 0.1 + 0.3 * rng.random(3)
  env = sky + _ground(dirs, 0.8, ground_albedo)
  return (env / max(mean_radiance(env), 1e-12)).astype(np.float32)


def low_key(rng, height: int = DEFAULT_HEIGHT) -> np.ndarray:
  """Mostly dark: one small intense key light and a faint rim light."""
  dirs = texel_directions(height)
  env = np.full(dirs.shape, 0.005, np.float64)
  key = _random_direction(rng, 0.1, 0.9)
  env += _lobe(dirs, key, rng.uniform(0.05, 0.12))[..., None] * (0.7 + 0.3 * rng.random(3)) * rng.uniform(200, 800)
  rim = -key + np.array([0, 0, 0.5])
  env += _lobe(dirs, rim, 0.3)[..., None] * (0.5 + 0.5 * rng.random(3)) * rng.uniform(1, 5)
  return (env / max(mean_radiance(env), 1e-12)).astype(np.float32)


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
  el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
  return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def sunsky(rng=None, height: int = DEFAULT_HEIGHT, *, elevation_deg: float | None = None,
           azimuth_deg: float | None = None, turbidity: float | None = None,
           sun_to_sky: float | None = None, sun_size_deg: float = 2.0, ground_albedo=(0.3, 0.27, 0.22)) -> np.ndarray:
  """Mitsuba's Hosek-Wilkie `sunsky` sky, baked to our map, plus a sun disc.

  The sky (sunsky with sun_scale 0; it is Z-up in world space like ours) is in
  physical units, so it is rescaled to unit mean over the upper hemisphere; a
  real sun is far below one texel, so it is added as a smooth disc whose peak
  is `sun_to_sky` times the mean sky radiance (1e5 is a realistic, extreme
  ratio); the lower hemisphere gets a ground fill of albedo x mean sky.
  """
  rng = np.random.default_rng(0) if rng is None else rng
  elevation_deg = rng.uniform(5, 75) if elevation_deg is None else elevation_deg
  azimuth_deg = rng.uniform(0, 360) if azimuth_deg is None else azimuth_deg
  turbidity = rng.uniform(2, 6) if turbidity is None else turbidity
  sun_to_sky = 10 ** rng.uniform(2, 4) if sun_to_sky is None else sun_to_sky
  sun = sun_direction(elevation_deg, azimuth_deg)
  dirs = texel_directions(height)
  sky = _bake_sunsky_sky(dirs, sun, turbidity)
  sky[dirs[..., 2] <= 0] = 0.0
  sky /= max(mean_radiance(sky, upper_only=True), 1e-12)
  env = sky + _ground(dirs, 1.0, ground_albedo)
  # at least ~a texel wide, so that texel-centre sampling cannot miss the sun
  size = np.radians(max(sun_size_deg, 0.7 * 180.0 / height))
  env += _lobe(dirs, sun, size)[..., None] * sun_to_sky * np.array([1.0, 0.92, 0.8])
  return env.astype(np.float32)


def _bake_sunsky_sky(dirs: np.ndarray, sun: np.ndarray, turbidity: float) -> np.ndarray:
  from datagen import backend  # noqa: PLC0415  (mitsuba only when a sky is asked for)
  mi = backend.mitsuba()
  import drjit as dr  # noqa: PLC0415
  emitter = mi.load_dict({"type": "sunsky", "sun_direction": sun.tolist(), "turbidity": float(turbidity),
                          "sun_scale": 0.0, "sky_scale": 1.0})
  flat = dirs.reshape(-1, 3).astype(np.float32)
  if backend.variant().startswith("scalar"):  # one direction at a time
    si = mi.SurfaceInteraction3f()
    values = np.empty((len(flat), 3))
    for k, d in enumerate(flat):
      si.wi = mi.Vector3f(*(-d).tolist())
      values[k] = np.array(emitter.eval(si), np.float64)
  else:
    si = dr.zeros(mi.SurfaceInteraction3f, len(flat))
    si.wi = mi.Vector3f(np.ascontiguousarray(-flat.T))
    values = np.array(emitter.eval(si), np.float64)
    values = values.T if values.shape[0] == 3 and values.shape[-1] != 3 else values
  return np.maximum(values.reshape(dirs.shape), 0.0)


GENERATORS = {"studio": studio, "overcast": overcast, "low_key": low_key, "sunsky": sunsky}


# ----------------------------------------------------------------------------- augmentation


@dataclasses.dataclass
class Augmentation:
  """How a base map was turned into the map a frame saw."""
  rotation_deg: float = 0.0    # azimuthal rotation about +Z (counter-clockwise seen from above)
  exposure: float = 1.0        # global multiplier
  white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel multipliers


def rotate_azimuth(envmap: np.ndarray, degrees: float) -> np.ndarray:
  """The map rotated by `degrees` about +Z: new(d) = old(Rz(-degrees) d).

  Rolls whole columns, so the angle is rounded to a multiple of 360 / W
  (returned maps are exact, never resampled); use `snap_rotation` to know it.
  """
  env = np.asarray(envmap)
  w = env.shape[1]
  shift = int(round(degrees / 360.0 * w))
  # phi = pi - 2 pi u: rotating by +a moves content to smaller u (columns to the left).
  return np.roll(env, -shift, axis=1)


def snap_rotation(degrees: float, width: int) -> float:
  return round(degrees / 360.0 * width) * 360.0 / width


def augment(envmap: np.ndarray, rng, *, rotate: bool = True, exposure_sigma: float = 0.5,
            white_balance_sigma: float = 0.1) -> tuple[np.ndarray, Augmentation]:
  """Random azimuthal rotation, log-normal exposure and white-balance jitter."""
  env = np.asarray(envmap, np.float32)
  rotation = snap_rotation(rng.uniform(0, 360), env.shape[1]) if rotate else 0.0
  exposure = float(2.0 ** rng.normal(0.0, exposure_sigma)) if exposure_sigma > 0 else 1.0
  wb = np.exp(rng.normal(0.0, white_balance_sigma, 3)) if white_balance_sigma > 0 else np.ones(3)
  wb = wb / np.mean(wb)
  out = rotate_azimuth(env, rotation) * exposure * wb.astype(np.float32)
  return out.astype(np.float32), Augmentation(float(rotation), exposure, tuple(float(x) for x in wb))
