"""Importers and exporters between other dataset layouts and our scene format.

* NeRF-synthetic (`transforms_train.json` / `transforms_test.json`, OpenGL c2w,
  `camera_angle_x`, RGBA PNGs whose alpha is the mask): import and export. The
  layout has no lighting field: a frame may carry an optional `"illumination"` (a
  string or integer id; frames with equal ids were lit alike). A frame without one
  gets illumination null (unknown), so relight measures whether the frames are lit
  alike instead of taking them as one lighting.
* NAVI (per-scene `annotations.json` with `camera.q` (w, x, y, z), `camera.t`,
  `focal_length` in pixels, `image_size` [h, w], `filename`, `split`; `images/`,
  `masks/`): import. NAVI's extrinsics are world-to-camera in OpenCV axes
  (x_cam = R(q) x_world + t). `wild_set` folders hold one lighting per image, so
  each image gets its own illumination id; multiview folders share one. NAVI's
  `val` split becomes our `test` split.

Importers write only `scene.json` (images stay where they are, referenced by
relative path) unless `downscale` > 1, which writes area-averaged copies.

An existing OUT/scene.json is replaced only when this importer wrote it (its
provenance says so: a rerun), or with overwrite / --overwrite.

CLI: python -m eval.importers {nerf-synthetic,navi} SRC --out DIR [--downscale K] [--overwrite]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from eval import cameras
from eval import imageio
from eval.atomic import atomic_write_text
from eval.atomic import check_output_dir
from eval.errors import InputError, int_at_least, run_cli
from eval.scene import SCENE_FILE, Bounds, Frame, Intrinsics, Scene, save_scene, set_default_reference, load_scene

# Optional per-frame key of transforms_*.json (ours; NeRF-synthetic has no lighting field).
ILLUMINATION_KEY = "illumination"


def _read_json(path: Path):
  if not path.exists():
    raise InputError(path, "file does not exist")
  try:
    return json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise InputError(path, f"cannot parse JSON ({e})") from None


def check_out(out: Path, importer: str, overwrite: bool = False, writes=()) -> None:
  """Refuses an `out` whose scene.json another tool (or person) wrote, unless overwrite.

  writes: the folders under `out` the import writes images into (downscaled copies): one that
  exists where there is no scene.json of ours holds someone else's files, refused too.
  """
  check_output_dir(out, SCENE_FILE, overwrite=True)  # a file in the way, an unwritable parent
  scene_file = out / SCENE_FILE
  if overwrite:
    return
  if not scene_file.exists():
    for sub in writes:
      if (out / sub).exists():
        raise InputError(out / sub, f"exists and holds no import of the {importer} importer (no {SCENE_FILE} "
                                    "beside it); choose another --out, or pass --overwrite to write into it")
    return
  try:
    written_by = json.loads(scene_file.read_text()).get("provenance", {}).get("importer")
  except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
    written_by = None
  if written_by != importer:
    raise InputError(scene_file, f"exists and was not written by the {importer} importer; "
                                 "choose another --out, or pass --overwrite to replace it")


def _rel(path: Path, root: Path) -> str:
  return os.path.relpath(path, root)


def _bounds_from_cameras(c2ws: list[np.ndarray]) -> Bounds:
  """Sphere around the point nearest to every optical axis (object-centric captures).

  Radius: 0.5 x the median camera distance, a conservative estimate that the
  reconstruction box can be tightened from with masks.
  """
  a = np.zeros((3, 3))
  b = np.zeros(3)
  for c2w in c2ws:
    d = -c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
    p = np.eye(3) - np.outer(d, d)
    a += p
    b += p @ c2w[:3, 3]
  center = np.linalg.lstsq(a, b, rcond=None)[0]
  dist = np.median([np.linalg.norm(c[:3, 3] - center) for c in c2ws])
  return Bounds(type="sphere", center=tuple(center.tolist()), radius=float(0.5 * dist))


def _downscaled(src: Path, out_root: Path, subdir: str, factor: int) -> Path:
  """Writes an area-averaged copy of `src` under out_root/subdir; returns its path."""
  pixels = imageio.read_image(src)
  h, w = (pixels.shape[0] // factor) * factor, (pixels.shape[1] // factor) * factor
  small = pixels[:h, :w].reshape(h // factor, factor, w // factor, factor, -1).mean(axis=(1, 3))
  dst = out_root / subdir / (src.stem + (".exr" if src.suffix.lower() == ".exr" else ".png"))
  if dst.suffix == ".exr":
    imageio.write_exr(dst, small)
  else:
    imageio.write_png(dst, small)
  return dst


def _nerf_synthetic_illumination(raw: dict, meta_path: Path, k: int) -> str | None:
  """Frame k's ILLUMINATION_KEY as an id, or None (unknown) where the frame has none."""
  value = raw.get(ILLUMINATION_KEY)
  if value is None:
    return None
  if isinstance(value, bool) or not isinstance(value, (str, int)) or value == "":
    raise InputError(meta_path, f"frame {k}: '{ILLUMINATION_KEY}' must be a non-empty string or an integer, "
                                f"got {value!r}")
  return str(value)


def import_nerf_synthetic(src, out=None, *, splits=("train", "test"), reference: int = 0,
                          overwrite: bool = False) -> Scene:
  """Imports a NeRF-synthetic scene folder; writes out/scene.json (out defaults to src)."""
  src = Path(src)
  out = Path(out) if out is not None else src
  check_out(out, "nerf_synthetic", overwrite)
  frames = []
  for split in splits:
    meta_path = src / f"transforms_{split}.json"
    meta = _read_json(meta_path)
    if not isinstance(meta, dict) or "camera_angle_x" not in meta or not isinstance(meta.get("frames"), list):
      raise InputError(meta_path, "missing 'camera_angle_x' or a 'frames' list")
    try:
      angle = float(meta["camera_angle_x"])
    except (TypeError, ValueError):
      raise InputError(meta_path, f"camera_angle_x is not a number: {meta['camera_angle_x']!r}") from None
    if not 0 < angle < np.pi:
      raise InputError(meta_path, f"camera_angle_x must be in (0, pi) radians, got {angle}")
    for k, raw in enumerate(meta["frames"]):
      try:
        rel = str(raw["file_path"])
        c2w = np.asarray(raw["transform_matrix"], np.float64)
      except (KeyError, TypeError, ValueError) as e:
        raise InputError(meta_path, f"frame {k} is malformed ({type(e).__name__}: {e})") from None
      image = (src / rel).resolve() if Path(rel).suffix else (src / (rel + ".png")).resolve()
      if not image.exists():
        raise InputError(image, f"image of {meta_path.name} frame {k} does not exist")
      h, w = imageio.image_size(image)
      problem = cameras.pose_problem(c2w)
      if problem:
        raise InputError(meta_path, f"frame {k}: {problem}")
      frames.append(Frame(
          name=f"{split}_{k:03d}", image=_rel(image, out), split=split, color_space="srgb",
          mask="alpha", intrinsics=Intrinsics.from_fov(angle, w, h),
          camera_to_world=c2w, illumination=_nerf_synthetic_illumination(raw, meta_path, k)))
  set_default_reference(frames, reference, src / f"transforms_{splits[0]}.json")
  scene = Scene(root=out, name=src.name, frames=frames,
                bounds=_bounds_from_cameras([f.camera_to_world for f in frames]),
                provenance={"importer": "nerf_synthetic", "source": str(src)},
                illuminations={i: {"map": None} for i in sorted({f.illumination for f in frames} - {None})})
  save_scene(scene, out)
  return scene


def export_nerf_synthetic(scene: Scene, out) -> None:
  """Writes transforms_{split}.json beside paths to the scene's images (square pixels,
  centred principal point, one field of view per split are required by the format)."""
  out = Path(out)
  for split in ("train", "test"):
    frames = scene.frames_in(split)
    if not frames:
      continue
    intr = frames[0].intrinsics
    for f in frames:
      i = f.intrinsics
      if (abs(i.fx - i.fy) > 1e-6 * i.fx or abs(i.cx - i.width / 2) > 1e-3 or abs(i.cy - i.height / 2) > 1e-3
          or abs(i.fx - intr.fx) > 1e-6 * intr.fx or i.width != intr.width):
        raise InputError(scene.root / "scene.json", f"frame {f.name!r}: NeRF-synthetic needs one square-pixel, centred camera per split")
    meta = {"camera_angle_x": float(cameras.camera_angle_x_from_focal(intr.fx, intr.width)),
            "frames": [{"file_path": _rel(scene.path(f.image), out),
                        "transform_matrix": np.asarray(f.camera_to_world).tolist(),
                        **({} if f.illumination is None else {ILLUMINATION_KEY: f.illumination})}
                       for f in frames]}
    atomic_write_text(out / f"transforms_{split}.json", json.dumps(meta, indent=1))


def import_navi(src, out=None, *, reference: int = 0, downscale: int = 1, overwrite: bool = False) -> Scene:
  """Imports one NAVI scene folder (e.g. `<object>/wild_set`); writes out/scene.json."""
  src = Path(src)
  out = Path(out) if out is not None else src
  check_out(out, "navi", overwrite, [f"images_{downscale}", f"masks_{downscale}"] if downscale > 1 else ())
  ann_path = src / "annotations.json"
  annotations = _read_json(ann_path)
  if not isinstance(annotations, list) or not annotations:
    raise InputError(ann_path, "expected a non-empty list of image annotations")
  wild = "wild" in src.name
  frames = []
  for k, ann in enumerate(annotations):
    try:
      q, t, focal = ann["camera"]["q"], ann["camera"]["t"], float(ann["camera"]["focal_length"])
      h, w = (int(v) for v in ann["image_size"])
      filename = ann["filename"]
      q, t = np.asarray(q, np.float64).reshape(4), np.asarray(t, np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as e:
      raise InputError(ann_path, f"annotation {k} is malformed ({type(e).__name__}: {e})") from None
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.linalg.norm(q) < 1e-8:
      raise InputError(ann_path, f"annotation {k} ({filename}): camera q/t are not finite or q is zero")
    image = src / "images" / filename
    mask = src / "masks" / (Path(filename).stem + ".png")
    if not image.exists():
      raise InputError(image, f"image of annotation {k} does not exist")
    size = imageio.image_size(image)
    if size != (h, w):
      raise InputError(image, f"image is {size[1]}x{size[0]} but annotations.json says {w}x{h}")
    if not mask.exists():
      raise InputError(mask, f"mask of annotation {k} does not exist")
    split = {"train": "train", "val": "test", "test": "test"}.get(ann.get("split", "train"))
    if split is None:
      raise InputError(ann_path, f"annotation {k}: unknown split {ann.get('split')!r}")
    illum = f"{src.name}/{Path(filename).stem}" if wild else str(ann.get("scene_name", src.name))
    f, h, w = focal / downscale, h // downscale, w // downscale
    frames.append(Frame(
        name=Path(filename).stem, image=str(image), mask=str(mask),
        split=split, color_space="srgb", intrinsics=Intrinsics(f, f, w / 2.0, h / 2.0, w, h),
        camera_to_world=cameras.world_to_camera_cv_to_c2w(q, t), illumination=illum))
  set_default_reference(frames, reference, ann_path)
  for frame in frames:  # every check passed: only now write anything
    image, mask = Path(frame.image), Path(frame.mask)
    if downscale > 1:
      image = _downscaled(image, out, f"images_{downscale}", downscale)
      mask = _downscaled(mask, out, f"masks_{downscale}", downscale)
    frame.image, frame.mask = _rel(image.resolve(), out.resolve()), _rel(mask.resolve(), out.resolve())
  scene = Scene(root=out, name=f"{src.parent.name}/{src.name}", frames=frames,
                bounds=_bounds_from_cameras([f.camera_to_world for f in frames]),
                provenance={"importer": "navi", "source": str(src), "downscale": downscale},
                illuminations={i: {"map": None} for i in sorted({f.illumination for f in frames})})
  save_scene(scene, out)
  return scene


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m eval.importers", description=__doc__.split("\n\n")[0])
  parser.add_argument("layout", choices=["nerf-synthetic", "navi"])
  parser.add_argument("src", type=Path)
  parser.add_argument("--out", type=Path, default=None, help="scene folder to write (default: SRC)")
  parser.add_argument("--overwrite", action="store_true",
                      help="replace an OUT/scene.json that this importer did not write")
  parser.add_argument("--reference", type=int_at_least(0), default=0, help="index of the reference training frame")
  parser.add_argument("--downscale", type=int_at_least(1), default=1,
                      help="NAVI: write images downscaled by this factor")
  args = parser.parse_args(argv)
  if args.layout == "nerf-synthetic" and args.downscale != 1:
    parser.error("argument --downscale: only the navi layout can be downscaled")
  return run_cli(lambda: _import(args))


def _import(args) -> None:
  if not args.src.is_dir():
    raise InputError(args.src, "source folder does not exist")
  if args.layout == "nerf-synthetic":
    scene = import_nerf_synthetic(args.src, args.out, reference=args.reference, overwrite=args.overwrite)
  else:
    scene = import_navi(args.src, args.out, reference=args.reference, downscale=args.downscale,
                        overwrite=args.overwrite)
  load_scene(scene.root)  # re-read what we wrote, with file checks
  print(f"wrote {scene.root / 'scene.json'}: {len(scene.frames_in('train'))} train, {len(scene.frames_in('test'))} test frames")


if __name__ == "__main__":
  sys.exit(main())
