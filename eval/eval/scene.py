"""The scene format: the contract between datagen, relight, nerfcast and eval.

A scene is a folder holding `scene.json` and the files it names (paths relative to
the folder). docs/scene_format.md is the human-readable specification; this module
is the reference reader and writer. Version 1 layout of `scene.json`:

  {"format": "mvrelight-scene", "version": 1, "name": str,
   "world_up": [0, 0, 1], "material_class": "standard" | "shiny" | "unknown",
   "bounds": {"type": "sphere", "center": [3], "radius": r}
             | {"type": "box", "min": [3], "max": [3]},
   "provenance": {...free-form: generator, seed, source...},
   "illuminations": {id: {"map": "lights/<id>.exr" | null, ...free-form}},
   "frames": [{"name": str, "image": path, "color_space": "srgb" | "linear",
               "mask": path | "alpha" | null,
               "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"},
               "camera_to_world": 4x4 (OpenGL axes, see eval.cameras),
               "split": "train" | "test", "illumination": id | null,
               "is_reference": bool,
               "extra_images": {set name: path}, "aovs": {name: path}}]}

Rules checked on load: a known format/version; valid poses (finite, orthonormal,
proper rotation); image and mask files present, readable and of the intrinsics'
size; exactly one training frame with `is_reference` (writers default it to the
first training frame); frame names unique.
"""
from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from eval import cameras
from eval import imageio
from eval.atomic import atomic_write_text
from eval.errors import InputError

FORMAT_NAME = "mvrelight-scene"
SCHEMA_VERSION = 1
SUPPORTED_VERSIONS = (1,)
SPLITS = ("train", "test")
MATERIAL_CLASSES = ("standard", "shiny", "unknown")
COLOR_SPACES = ("srgb", "linear")
SCENE_FILE = "scene.json"


@dataclasses.dataclass
class Intrinsics:
  fx: float
  fy: float
  cx: float
  cy: float
  width: int
  height: int

  def matrix(self) -> np.ndarray:
    return cameras.intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

  @classmethod
  def from_fov(cls, camera_angle_x: float, width: int, height: int) -> Intrinsics:
    f = float(cameras.focal_from_camera_angle_x(camera_angle_x, width))
    return cls(f, f, width / 2.0, height / 2.0, int(width), int(height))


@dataclasses.dataclass
class Frame:
  name: str
  image: str
  intrinsics: Intrinsics
  camera_to_world: np.ndarray
  split: str
  color_space: str = "srgb"
  mask: str | None = None
  illumination: str | None = None
  is_reference: bool = False
  extra_images: dict[str, str] = dataclasses.field(default_factory=dict)
  aovs: dict[str, str] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Bounds:
  """Region holding the object: a sphere (center, radius) or an axis-aligned box."""
  type: str = "sphere"
  center: tuple[float, float, float] = (0.0, 0.0, 0.0)
  radius: float = 1.0
  min: tuple[float, float, float] | None = None
  max: tuple[float, float, float] | None = None

  def box(self) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) corners of the axis-aligned box enclosing the bounds."""
    if self.type == "box":
      return np.asarray(self.min, np.float64), np.asarray(self.max, np.float64)
    c = np.asarray(self.center, np.float64)
    return c - self.radius, c + self.radius

  def to_dict(self) -> dict:
    if self.type == "box":
      return {"type": "box", "min": list(map(float, self.min)), "max": list(map(float, self.max))}
    return {"type": "sphere", "center": list(map(float, self.center)), "radius": float(self.radius)}


@dataclasses.dataclass
class Scene:
  root: Path
  name: str
  frames: list[Frame]
  bounds: Bounds = dataclasses.field(default_factory=Bounds)
  material_class: str = "unknown"
  provenance: dict[str, Any] = dataclasses.field(default_factory=dict)
  illuminations: dict[str, dict] = dataclasses.field(default_factory=dict)
  world_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
  version: int = SCHEMA_VERSION

  def frames_in(self, split: str) -> list[Frame]:
    return [f for f in self.frames if f.split == split]

  @property
  def reference(self) -> Frame:
    refs = [f for f in self.frames if f.split == "train" and f.is_reference]
    if len(refs) != 1:
      raise InputError(self.root / SCENE_FILE, f"expected exactly one reference training frame, found {len(refs)}")
    return refs[0]

  @property
  def reference_index(self) -> int:
    """Index of the reference frame within the training split."""
    return [f.name for f in self.frames_in("train")].index(self.reference.name)

  def illumination_ids(self, split: str = "train") -> list[str | None]:
    return [f.illumination for f in self.frames_in(split)]

  def lit_alike(self, split: str = "train") -> bool:
    """True when every frame of the split carries the same known illumination id."""
    ids = self.illumination_ids(split)
    return bool(ids) and None not in ids and len(set(ids)) == 1

  def path(self, relative: str) -> Path:
    return self.root / relative

  def to_dict(self) -> dict:
    return {
        "format": FORMAT_NAME,
        "version": SCHEMA_VERSION,
        "name": self.name,
        "world_up": list(map(float, self.world_up)),
        "material_class": self.material_class,
        "bounds": self.bounds.to_dict(),
        "provenance": self.provenance,
        "illuminations": self.illuminations,
        "frames": [_frame_to_dict(f) for f in self.frames],
    }


def _frame_to_dict(frame: Frame) -> dict:
  d = {
      "name": frame.name,
      "image": frame.image,
      "color_space": frame.color_space,
      "mask": frame.mask,
      "intrinsics": dataclasses.asdict(frame.intrinsics),
      "camera_to_world": np.asarray(frame.camera_to_world, np.float64).tolist(),
      "split": frame.split,
      "illumination": frame.illumination,
      "is_reference": bool(frame.is_reference),
  }
  if frame.extra_images:
    d["extra_images"] = dict(frame.extra_images)
  if frame.aovs:
    d["aovs"] = dict(frame.aovs)
  return d


def set_default_reference(frames: list[Frame], index: int = 0, where=None) -> None:
  """Flags training frame `index` (default: the first) as the reference if none is.

  An index outside the training frames is an InputError naming `where` (the source file)."""
  train = [f for f in frames if f.split == "train"]
  if train and not 0 <= index < len(train):
    raise InputError(where, f"--reference {index} is out of range: {len(train)} training frames")
  if train and not any(f.is_reference for f in train):
    train[index].is_reference = True


# ----------------------------------------------------------------------------- reading


def _scene_json(path) -> Path:
  path = Path(path)
  return path / SCENE_FILE if path.is_dir() or path.suffix != ".json" else path


def scene_from_dict(data: dict, root, where=None) -> Scene:
  """Builds and validates the structure (not the files) of a scene dict."""
  root = Path(root)
  where = Path(where) if where is not None else root / SCENE_FILE
  if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
    raise InputError(where, f"not a scene file: 'format' must be {FORMAT_NAME!r}")
  version = data.get("version")
  if version not in SUPPORTED_VERSIONS:
    raise InputError(where, f"unknown schema version {version!r} (this reader supports {list(SUPPORTED_VERSIONS)})")
  material = data.get("material_class", "unknown")
  if material not in MATERIAL_CLASSES:
    raise InputError(where, f"material_class must be one of {MATERIAL_CLASSES}, got {material!r}")
  frames = []
  raw_frames = data.get("frames")
  if not isinstance(raw_frames, list) or not raw_frames:
    raise InputError(where, "'frames' must be a non-empty list")
  for k, raw in enumerate(raw_frames):
    frames.append(_frame_from_dict(raw, f"{where} (frame {k})"))
  names = [f.name for f in frames]
  if len(set(names)) != len(names):
    dup = sorted({n for n in names if names.count(n) > 1})
    raise InputError(where, f"frame names must be unique, repeated: {dup}")
  bounds_raw = dict(data.get("bounds") or {"type": "sphere"})
  try:
    bounds = Bounds(**bounds_raw)
  except TypeError as e:
    raise InputError(where, f"bad 'bounds': {e}") from None
  if bounds.type not in ("sphere", "box") or (bounds.type == "box" and (bounds.min is None or bounds.max is None)):
    raise InputError(where, f"bad 'bounds': {bounds_raw}")
  scene = Scene(
      root=root, name=str(data.get("name", root.name)), frames=frames, bounds=bounds,
      material_class=material, provenance=dict(data.get("provenance") or {}),
      illuminations=dict(data.get("illuminations") or {}),
      world_up=tuple(data.get("world_up", (0.0, 0.0, 1.0))), version=version)
  train = scene.frames_in("train")
  if not train:
    raise InputError(where, "scene has no training frames")
  n_ref = sum(f.is_reference for f in train)
  if n_ref != 1:
    what = "no reference frame" if n_ref == 0 else f"{n_ref} reference frames"
    raise InputError(where, f"{what}: exactly one training frame must have is_reference: true")
  if any(f.is_reference for f in scene.frames_in("test")):
    raise InputError(where, "a test frame is flagged is_reference; the reference must be a training frame")
  return scene


def _check_intrinsics_types(intr, where) -> None:
  """int() and float() would accept "64" or 63.7 silently: sizes must be integers, the rest numbers."""
  if not isinstance(intr, dict):
    return  # reported below as a malformed entry
  for key in ("fx", "fy", "cx", "cy", "width", "height"):
    value = intr.get(key)
    kinds = (int,) if key in ("width", "height") else (int, float)
    if key in intr and (isinstance(value, bool) or not isinstance(value, kinds)):
      raise InputError(where, f"intrinsics.{key} must be {'an integer' if kinds == (int,) else 'a number'}, "
                              f"got {value!r}")


def _frame_from_dict(raw: dict, where: str) -> Frame:
  try:
    intr = raw["intrinsics"]
    _check_intrinsics_types(intr, where)
    intrinsics = Intrinsics(float(intr["fx"]), float(intr["fy"]), float(intr["cx"]), float(intr["cy"]),
                            int(intr["width"]), int(intr["height"]))
    c2w = np.asarray(raw["camera_to_world"], np.float64)
    frame = Frame(
        name=str(raw.get("name", Path(raw["image"]).stem)), image=str(raw["image"]),
        intrinsics=intrinsics, camera_to_world=c2w, split=str(raw["split"]),
        color_space=str(raw.get("color_space", "srgb")), mask=raw.get("mask"),
        illumination=raw.get("illumination"), is_reference=bool(raw.get("is_reference", False)),
        extra_images=dict(raw.get("extra_images") or {}), aovs=dict(raw.get("aovs") or {}))
  except (KeyError, TypeError, ValueError) as e:
    raise InputError(where, f"malformed frame entry ({type(e).__name__}: {e})") from None
  if frame.split not in SPLITS:
    raise InputError(where, f"split must be one of {SPLITS}, got {frame.split!r}")
  if frame.color_space not in COLOR_SPACES:
    raise InputError(where, f"color_space must be one of {COLOR_SPACES}, got {frame.color_space!r}")
  if min(intrinsics.width, intrinsics.height) <= 0 or not np.all(np.isfinite([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])) or min(intrinsics.fx, intrinsics.fy) <= 0:
    raise InputError(where, f"invalid intrinsics {dataclasses.asdict(intrinsics)}")
  problem = cameras.pose_problem(c2w)
  if problem:
    raise InputError(where, problem)
  return frame


def load_scene(path, *, check_files: bool = True, require_test: bool = False) -> Scene:
  """Reads and validates a scene folder (or its scene.json).

  check_files: open every image/mask header and compare sizes with the intrinsics.
  require_test: a scene without test frames is an error (eval needs them).
  """
  json_path = _scene_json(path)
  if not json_path.exists():
    raise InputError(json_path, "scene file does not exist")
  try:
    data = json.loads(json_path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise InputError(json_path, f"cannot parse scene file ({e})") from None
  scene = scene_from_dict(data, json_path.parent, json_path)
  if require_test and not scene.frames_in("test"):
    raise InputError(json_path, "scene has zero test frames")
  if check_files:
    for frame in scene.frames:
      _check_frame_files(scene, frame)
  return scene


def _check_frame_files(scene: Scene, frame: Frame) -> None:
  expected = (frame.intrinsics.height, frame.intrinsics.width)
  image_path = scene.path(frame.image)
  size = imageio.image_size(image_path)
  if size != expected:
    raise InputError(image_path, f"image is {size[1]}x{size[0]} but frame {frame.name!r} intrinsics say {expected[1]}x{expected[0]}")
  if frame.mask not in (None, "alpha"):
    mask_path = scene.path(frame.mask)
    if not mask_path.exists():
      raise InputError(mask_path, f"mask of frame {frame.name!r} does not exist")
    msize = imageio.image_size(mask_path)
    if msize != expected:
      raise InputError(mask_path, f"mask is {msize[1]}x{msize[0]} but its image is {expected[1]}x{expected[0]}")
  for set_name, rel in frame.extra_images.items():
    p = scene.path(rel)
    if imageio.image_size(p) != expected:
      raise InputError(p, f"'{set_name}' image of frame {frame.name!r} differs in size from the frame's image")


def save_scene(scene: Scene, root=None) -> Path:
  """Writes scene.json atomically (write the images first). Returns its path."""
  root = Path(root) if root is not None else scene.root
  data = scene.to_dict()
  scene_from_dict(copy.deepcopy(data), root)  # never write a file our reader rejects
  path = root / SCENE_FILE
  atomic_write_text(path, json.dumps(data, indent=1))
  return path


# ----------------------------------------------------------------------------- arrays


@dataclasses.dataclass
class SplitData:
  """One split as arrays ready for jax.

  images [N, H, W, 3] float32; masks [N, H, W] float32 in [0, 1] or None;
  camera_to_world [N, 4, 4] float32 (OpenGL); intrinsics [N, 3, 3] float32;
  illumination_ids: per-frame id or None; reference_index: index of the
  reference frame in this split (None for test).
  """
  names: list[str]
  images: np.ndarray
  masks: np.ndarray | None
  camera_to_world: np.ndarray
  intrinsics: np.ndarray
  color_space: str
  illumination_ids: list[str | None]
  reference_index: int | None
  paths: list[Path]

  @property
  def height(self) -> int:
    return self.images.shape[1]

  @property
  def width(self) -> int:
    return self.images.shape[2]

  def rays(self) -> dict:
    """Per-pixel rays [N, H, W, ...] (see eval.cameras.pixel_rays)."""
    return cameras.pixel_rays(self.intrinsics, self.camera_to_world, self.height, self.width)


def load_split(scene: Scene, split: str = "train", *, image_set: str | None = None,
               color_space: str = "linear", background=None) -> SplitData:
  """Loads the images of one split.

  image_set: None for the frames' own images, or the name of an `extra_images`
    set (e.g. "relit_gt"): the same views rendered another way.
  color_space: "linear" or "srgb": converts each image from its stored space.
  background: if given (RGB in the requested space), composites over it with the mask.
  """
  if color_space not in COLOR_SPACES:
    raise ValueError(f"color_space must be one of {COLOR_SPACES}, got {color_space!r}")
  frames = scene.frames_in(split)
  if not frames:
    raise InputError(scene.root / SCENE_FILE, f"scene has zero {split} frames")
  images, masks, paths = [], [], []
  has_masks = [f.mask is not None for f in frames]
  if any(has_masks) and not all(has_masks):
    missing = frames[has_masks.index(False)]
    raise InputError(scene.root / SCENE_FILE, f"frame {missing.name!r} has no mask while other {split} frames do")
  shape = None
  for frame in frames:
    rel = frame.image if image_set is None else frame.extra_images.get(image_set)
    if rel is None:
      raise InputError(scene.root / SCENE_FILE, f"frame {frame.name!r} has no {image_set!r} image")
    path = scene.path(rel)
    pixels = imageio.read_image(path)
    stored_space = frame.color_space if image_set is None else ("linear" if path.suffix.lower() == ".exr" else "srgb")
    expected = (frame.intrinsics.height, frame.intrinsics.width)
    if pixels.shape[:2] != expected:
      raise InputError(path, f"image is {pixels.shape[1]}x{pixels.shape[0]} but intrinsics say {expected[1]}x{expected[0]}")
    if shape is not None and pixels.shape[:2] != shape:
      raise InputError(path, f"image size {pixels.shape[1]}x{pixels.shape[0]} differs from the split's {shape[1]}x{shape[0]}")
    shape = pixels.shape[:2]
    if pixels.shape[-1] not in (1, 3, 4):
      raise InputError(path, f"expected 1, 3 or 4 channels, got {pixels.shape[-1]}")
    if not np.all(np.isfinite(pixels)):
      raise InputError(path, "image has NaN or infinite pixels")
    rgb = np.broadcast_to(pixels[..., :3], pixels.shape[:2] + (3,)) if pixels.shape[-1] != 1 else np.repeat(pixels, 3, -1)
    rgb = np.ascontiguousarray(rgb, np.float32)
    if stored_space != color_space:
      rgb = (imageio.srgb_to_linear(rgb) if color_space == "linear" else imageio.linear_to_srgb(np.clip(rgb, 0, None))).astype(np.float32)
    images.append(rgb)
    paths.append(path)
    if frame.mask is not None:
      masks.append(_read_mask(scene, frame, pixels, path))
  mask_arr = np.stack(masks) if masks else None
  image_arr = np.stack(images)
  if background is not None and mask_arr is not None:
    bg = np.asarray(background, np.float32).reshape(1, 1, 1, 3)
    image_arr = image_arr * mask_arr[..., None] + bg * (1.0 - mask_arr[..., None])
  names = [f.name for f in frames]
  ref = next((k for k, f in enumerate(frames) if f.is_reference), None)
  return SplitData(
      names=names, images=image_arr, masks=mask_arr,
      camera_to_world=np.stack([f.camera_to_world for f in frames]).astype(np.float32),
      intrinsics=np.stack([f.intrinsics.matrix() for f in frames]).astype(np.float32),
      color_space=color_space, illumination_ids=[f.illumination for f in frames],
      reference_index=ref, paths=paths)


def _read_mask(scene: Scene, frame: Frame, pixels: np.ndarray, image_path: Path) -> np.ndarray:
  if frame.mask == "alpha":
    if pixels.shape[-1] != 4:
      raise InputError(image_path, f"frame {frame.name!r} takes its mask from alpha but the image has no alpha channel")
    return np.ascontiguousarray(pixels[..., 3], np.float32)
  mask_path = scene.path(frame.mask)
  if not mask_path.exists():
    raise InputError(mask_path, f"mask of frame {frame.name!r} does not exist")
  mask = imageio.read_image(mask_path)
  if mask.shape[:2] != pixels.shape[:2]:
    raise InputError(mask_path, f"mask is {mask.shape[1]}x{mask.shape[0]} but its image is {pixels.shape[1]}x{pixels.shape[0]}")
  return np.ascontiguousarray(mask[..., 0], np.float32)
