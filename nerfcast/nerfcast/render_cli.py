"""Render a trained run: test views, depth and normal maps, a turntable video.

  python -m nerfcast.render_cli --run RUN_DIR --scene SCENE_DIR [--out DIR]
      [--turntable_frames 24] [--fps 12] [--chunk 4096]

Writes into `<out>` (default `<run>/render`):
  test_preds/<frame_name>.png   predictions named after the test frames (what eval's CLI reads)
  train_preds/<frame_name>.png  with --training_views: every training view as under the reference's
                                light (the reference's per-image code): relight.cli's --prior
  depth/<frame_name>.png        depth, normalised to the scene's near/far range (16-bit)
  normals/<frame_name>.png      density normals (and normals_pred/ when the model has them) as (n+1)/2
  turntable.mp4                 an orbit about world up at the training cameras' mean elevation
  render_info.json              checkpoint step, image set and the metrics CLI inputs

The folder appears complete or not at all (render_info.json is written last);
an existing `<out>` without render_info.json is refused unless --overwrite.
Rendering is chunked (nerfcast.render_views), so memory is bounded by the
chunk size, whatever the image size.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from eval import imageio
from eval.atomic import atomic_dir, atomic_path, check_output_dir
from eval.errors import InputError, int_at_least, run_cli
from nerfcast import train as train_lib
from nerfcast.render_views import (depth_to_unit, make_render_chunk, normals_to_unit, render_images,
                                   to_display)

log = logging.getLogger(__name__)
RENDER_INFO = "render_info.json"  # written last: marks a finished render folder


def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
  """uint8-convertible frames [F, H, W, 3] in [0, 1] -> an H.264 mp4 (written atomically)."""
  import imageio.v2 as iio  # imageio-ffmpeg backend
  frames = (np.clip(frames, 0, 1) * 255 + 0.5).astype(np.uint8)
  pad_h, pad_w = (-frames.shape[1]) % 16, (-frames.shape[2]) % 16  # codec-friendly size
  frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
  with atomic_path(path) as tmp:
    writer = iio.get_writer(str(tmp), format="FFMPEG", fps=fps, codec="libx264", quality=8,
                            macro_block_size=16, pixelformat="yuv420p")
    for f in frames:
      writer.append_data(f)
    writer.close()


def render_run(run_dir, scene_dir, out_dir=None, *, turntable_frames: int = 24, fps: int = 12,
               chunk: int = 4096, step: int | None = None, num_devices: int | None = None,
               progress: bool = True, overwrite: bool = False, training_views: bool = False) -> Path:
  """Renders everything listed in the module docstring; returns the output folder."""
  run_dir = Path(run_dir)
  out = Path(out_dir) if out_dir is not None else run_dir / "render"
  check_output_dir(out, RENDER_INFO, overwrite)
  trainer = train_lib.Trainer.from_run(run_dir, scene_dir, num_devices=num_devices, step=step)
  data, mesh = trainer.data, trainer.mesh
  if data.test is None and not training_views:
    raise InputError(Path(scene_dir) / "scene.json", "scene has no test frames to render (--training_views "
                                                     "renders its training views)")
  render_chunk = make_render_chunk(trainer.model_graphdef, mesh, trainer.compute_dtype)
  color_space = data.config.color_space
  test_names = [] if data.test is None else list(data.test.names)
  outputs = {} if data.test is None else render_images(render_chunk, trainer.model_state, data.test.rays, mesh,
                                                       chunk, progress)
  train_rgb = None
  if training_views:
    train_rgb = render_images(render_chunk, trainer.model_state, data.reference_lit_rays().rays, mesh, chunk,
                              progress)["rgb"]
  frames = None
  if turntable_frames > 0:
    rays = data.turntable_rays(turntable_frames)
    frames = render_images(render_chunk, trainer.model_state, rays, mesh, chunk, progress)["rgb"]
  info = {"run": str(run_dir), "scene": str(scene_dir), "step": trainer.step,
          "image_set": data.config.image_set, "color_space": color_space,
          "test_frames": test_names, "turntable_frames": turntable_frames}
  if training_views:
    info["training_frames"] = list(data.train.names)
  with atomic_dir(out, RENDER_INFO, info, overwrite=overwrite) as tmp:
    _write_outputs(tmp, data, outputs, train_rgb, frames, color_space, fps, progress)
  log.info("rendered %d test views%s of step %d to %s", len(test_names),
           f" and {len(data.train.names)} training views" if training_views else "", trainer.step, out)
  return out


def _write_outputs(out: Path, data, outputs: dict, train_rgb, frames, color_space: str, fps: int,
                   progress: bool) -> None:
  for name, rgb in zip(data.train.names, [] if train_rgb is None else train_rgb):
    imageio.write_png(out / "train_preds" / f"{name}.png", to_display(rgb, color_space))
  for i, name in enumerate(tqdm([] if data.test is None else data.test.names, desc="write", disable=not progress)):
    imageio.write_png(out / "test_preds" / f"{name}.png", to_display(outputs["rgb"][i], color_space))
    if "depth" in outputs:
      unit = depth_to_unit(outputs["depth"][i], data.test.rays["near"][i], data.test.rays["far"][i])
      imageio.write_png(out / "depth" / f"{name}.png", unit[..., None], bits=16)
    for key in ("normals", "normals_pred"):
      if key in outputs:
        imageio.write_png(out / key / f"{name}.png", normals_to_unit(outputs[key][i]))
  if frames is not None:
    write_video(out / "turntable.mp4", to_display(frames, color_space), fps)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m nerfcast.render_cli", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--run", required=True, help="run folder written by nerfcast.train")
  parser.add_argument("--scene", required=True, help="scene folder (its test frames are rendered)")
  parser.add_argument("--out", default=None, help="output folder (default RUN/render)")
  parser.add_argument("--overwrite", action="store_true",
                      help="replace an existing --out that is not a finished render (it is deleted)")
  parser.add_argument("--step", type=int_at_least(0), default=None, help="checkpoint step (default: latest)")
  parser.add_argument("--turntable_frames", type=int_at_least(0), default=24, help="0 disables the video")
  parser.add_argument("--fps", type=int_at_least(1), default=12)
  parser.add_argument("--chunk", type=int_at_least(1), default=4096, help="rays per device call (bounds memory)")
  parser.add_argument("--num_devices", type=int_at_least(1), default=None)
  parser.add_argument("--training_views", action="store_true",
                      help="also render the training views under the reference's light (train_preds/)")
  args = parser.parse_args(argv)
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  return run_cli(lambda: print(render_run(
      args.run, args.scene, args.out, turntable_frames=args.turntable_frames, fps=args.fps, chunk=args.chunk,
      step=args.step, num_devices=args.num_devices, overwrite=args.overwrite,
      training_views=args.training_views)))


if __name__ == "__main__":
  sys.exit(main())
