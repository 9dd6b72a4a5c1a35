"""Evaluate prediction folders against a scene's test split; write results.json and tables.

  python -m eval.cli --scene SCENE_DIR --pred METHOD=PRED_DIR [--pred ...] --out OUT_DIR \
      [--protocol full|illuminerf|object] [--align none|median|robust] [--lpips alex|vgg]
  python -m eval.cli --combine OUT_A/results.json OUT_B/results.json ... --out TABLE_DIR

Prediction folder: one image per test frame, named after the frame: `<frame name>.png` (8/16-bit
sRGB) or `<frame name>.exr` (linear, converted to sRGB). An alpha channel is ignored. Metrics are
computed in sRGB display space against the ground truth loaded as sRGB.

Outputs (each file written atomically, results.json last; nothing is written if any input is
bad): results.json (per-image and mean metrics per method, the protocol), table.md, table.csv,
table.tex (eval.tables), config.gin (the resolved gin config), grid.png (ground truth, each
method and its error map for the first test frames; --no-grid skips it), and eval_info.json last
(what was evaluated). An existing --out must be empty or an earlier output of eval.cli, unless
--overwrite (files of the same name are replaced; nothing else is touched).
"""
import argparse
import datetime
import io
import json
import sys
from pathlib import Path

import gin
import numpy as np
from tqdm import tqdm

from eval import imageio
from eval import protocol as protocol_lib
from eval import scene as scene_lib
from eval import tables
from eval.atomic import atomic_write_bytes, atomic_write_text, check_output_dir
from eval.errors import InputError, run_cli
from eval.gin_files import bad_value, parse_gin

RESULTS_FORMAT = "mvrelight-eval-results"
RESULTS_VERSION = 1
EVAL_INFO = "eval_info.json"  # written last: the folder is a finished output of eval.cli
OUT_MARKERS = (EVAL_INFO, "results.json")  # results.json: outputs from before EVAL_INFO
PRED_SUFFIXES = (".png", ".exr")


def parse_pred(spec: str) -> tuple[str, Path]:
  """METHOD=FOLDER. A method's name may hold '=' (Table 3's 'ours, N = 1'), and so may a path:
  the split taken is the first whose FOLDER exists, else the first (the folder check then
  names the folder that is missing)."""
  splits = [(spec[:i], spec[i + 1:]) for i, ch in enumerate(spec) if ch == "=" and 0 < i < len(spec) - 1]
  if not splits:
    raise argparse.ArgumentTypeError(f"--pred wants METHOD=FOLDER, got {spec!r}")
  method, folder = next((s for s in splits if Path(s[1]).is_dir()), splits[0])
  return method, Path(folder)


def find_prediction(folder: Path, name: str) -> Path:
  found = [folder / f"{name}{s}" for s in PRED_SUFFIXES if (folder / f"{name}{s}").is_file()]
  if not found:
    raise InputError(folder / f"{name}.png", "prediction for test frame "
                     f"{name!r} is missing (expected {name}.png or {name}.exr)")
  if len(found) > 1:
    raise InputError(found[0], f"ambiguous prediction: both {found[0].name} and {found[1].name}")
  return found[0]


def read_predictions(folder: Path, names: list[str], size: tuple[int, int]) -> np.ndarray:
  """Reads <folder>/<name>.{png,exr} for every test frame. Returns sRGB float32 [N,H,W,3]."""
  if not folder.is_dir():
    raise InputError(folder, "prediction folder does not exist")
  stems = {p.stem for p in folder.iterdir() if p.suffix.lower() in PRED_SUFFIXES}
  unexpected = sorted(stems - set(names))
  if unexpected:
    raise InputError(folder, f"{len(stems)} predicted images for {len(names)} test frames; "
                     f"not test frames: {', '.join(unexpected[:5])}")
  images = []
  for name in names:
    path = find_prediction(folder, name)
    pixels = imageio.read_image(path)
    if pixels.shape[:2] != size:
      raise InputError(path, f"predicted image is {pixels.shape[1]}x{pixels.shape[0]} but the "
                       f"ground truth is {size[1]}x{size[0]}")
    if pixels.shape[-1] not in (3, 4):
      raise InputError(path, f"expected an RGB(A) image, got {pixels.shape[-1]} channels")
    rgb = pixels[..., :3]
    if not np.all(np.isfinite(rgb)):
      raise InputError(path, "predicted image has NaN or infinite pixels")
    if path.suffix.lower() == ".exr":
      rgb = imageio.linear_to_srgb(np.clip(rgb, 0.0, None))
    images.append(np.asarray(rgb, np.float32))
  return np.stack(images)


def error_grid(gt, preds: dict, names, max_rows: int = 6) -> bytes:
  """PNG bytes: one row per test frame (up to max_rows): GT, then each method and its |error|."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  rows = min(len(names), max_rows)
  cols = 1 + 2 * len(preds)
  fig, axes = plt.subplots(rows, cols, figsize=(1.8 * cols, 1.8 * rows), squeeze=False)
  for r in range(rows):
    panels = [("ground truth", gt[r], None)]
    for method, images in preds.items():
      err = np.abs(images[r] - gt[r]).mean(-1)
      panels += [(method, images[r], None), (f"|{method} - gt|", err, "inferno")]
    for ax, (title, img, cmap) in zip(axes[r], panels):
      ax.imshow(np.clip(img, 0, 1), cmap=cmap, vmin=0, vmax=1 if cmap is None else 0.25)
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(title, fontsize=8)
    axes[r][0].set_ylabel(names[r], fontsize=7)
  fig.tight_layout()
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=100)
  plt.close(fig)
  return buf.getvalue()


def evaluate_scene(scene_dir, preds: list[tuple[str, Path]], protocol, images_out=None) -> dict:
  """Evaluates every method on the scene's test split. Returns the results.json dict.

  images_out: if a dict, receives the ground truth and predictions (sRGB) for `error_grid`.
  """
  scene = scene_lib.load_scene(scene_dir, require_test=True)
  gt = scene_lib.load_split(scene, "test", color_space="srgb")
  if images_out is not None:
    images_out.update(gt=gt.images, names=gt.names, preds={})
  methods = {}
  for method, folder in tqdm(preds, desc=f"eval {scene.name}", unit="method",
                             disable=len(preds) < 2):
    pred = read_predictions(folder, gt.names, (gt.height, gt.width))
    try:
      res = protocol_lib.evaluate_arrays(pred, gt.images, gt.masks, protocol, names=gt.names)
    except InputError as e:  # array-level problems: point at the files
      raise InputError(_input_path(scene, gt, e.path), e.problem) from None
    del res["protocol"]  # recorded once, at the top
    if images_out is not None:
      images_out["preds"][method] = pred
    methods[method] = {"predictions": str(folder), **res}
  return {
      "format": RESULTS_FORMAT, "version": RESULTS_VERSION,
      "scene": {"name": scene.name, "path": str(Path(scene_dir)),
                "material_class": scene.material_class},
      "split": "test", "protocol": protocol.as_dict(), "methods": methods,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
  }


def _input_path(scene, gt, where):
  """The file behind an evaluate_arrays error: a frame's image, or scene.json for masks."""
  if where in gt.names:
    return gt.paths[gt.names.index(where)]
  return scene.root / scene_lib.SCENE_FILE


def table_files(results: list[dict]) -> dict:
  return {"table.md": tables.markdown(results), "table.csv": tables.csv_text(results),
          "table.tex": tables.latex(results)}


def write_outputs(out: Path, files: dict, info: dict) -> None:
  """Writes each file atomically; results.json, then EVAL_INFO (`info`) last, so EVAL_INFO's
  presence means a complete set, and marks the folder as eval's own (a rerun may write into it)."""
  names = sorted(files, key=lambda n: n == "results.json")
  for name in names:
    if isinstance(files[name], bytes):
      atomic_write_bytes(out / name, files[name])
    else:
      atomic_write_text(out / name, files[name])
  atomic_write_text(out / EVAL_INFO, json.dumps(info, indent=1, sort_keys=True) + "\n")


def load_results(path) -> dict:
  path = Path(path)
  try:
    data = json.loads(path.read_text())
  except FileNotFoundError:
    raise InputError(path, "results file does not exist") from None
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise InputError(path, f"cannot parse results file ({e})") from None
  if data.get("format") != RESULTS_FORMAT or data.get("version") != RESULTS_VERSION:
    raise InputError(path, f"not a {RESULTS_FORMAT} v{RESULTS_VERSION} file")
  return data


def build_parser():
  p = argparse.ArgumentParser(
      prog="python -m eval.cli", description=__doc__,
      formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--scene", type=Path, help="scene folder (holds scene.json)")
  p.add_argument("--pred", action="append", type=parse_pred, default=[], metavar="METHOD=DIR",
                 help="a method's prediction folder (repeatable)")
  p.add_argument("--combine", nargs="+", type=Path, metavar="RESULTS_JSON",
                 help="instead of evaluating: tabulate several scenes' results.json")
  p.add_argument("--out", type=Path, required=True,
                 help="output folder: new, empty, or an earlier output of eval.cli (files of the same name are replaced)")
  p.add_argument("--overwrite", action="store_true",
                 help="write into an existing --out that is not an output of eval.cli (files of the same name are replaced)")
  p.add_argument("--protocol", choices=sorted(protocol_lib.PROTOCOLS), default=None,
                 help="evaluation protocol preset (default: full, or the gin binding)")
  p.add_argument("--align", choices=protocol_lib.ALIGN_MODES, default=None,
                 help="per-channel scale alignment (overrides the preset)")
  p.add_argument("--lpips", choices=("alex", "vgg"), default=None, help="LPIPS network")
  p.add_argument("--grid", action=argparse.BooleanOptionalAction, default=True,
                 help="also write grid.png: ground truth, predictions and error maps")
  p.add_argument("--gin_file", action="append", default=[], help="gin files (gin_configs/eval)")
  p.add_argument("--gin_param", action="append", default=[], help="gin bindings")
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  return run_cli(lambda: _run(args))


def _run(args) -> int:
  # A fresh config per call (main() also runs in-process from tests and other stages); gin
  # files may `include` paths relative to the checkout root.
  parse_gin(args.gin_file, args.gin_param, search_root=Path(__file__).resolve().parents[2])
  # A folder of someone else's files is refused (its table.md would be replaced), an unwritable parent too.
  check_output_dir(args.out, OUT_MARKERS, args.overwrite, overwrite_does="write into it")
  if args.combine:
    if args.scene or args.pred:
      raise InputError(args.out, "--combine takes results files, not --scene/--pred")
    results = [load_results(p) for p in args.combine]
    files = table_files(results)
  else:
    if args.scene is None or not args.pred:
      raise InputError(args.out, "give --scene and at least one --pred METHOD=DIR")
    overrides = {k: v for k, v in (("name", args.protocol), ("align", args.align),
                                   ("lpips_net", args.lpips)) if v is not None}
    try:
      protocol = protocol_lib.make_protocol(**overrides)
    except ValueError as e:  # the flags are argparse choices: a bad value came from gin
      raise bad_value(e, args.gin_file) from None
    images = {} if args.grid else None
    results = evaluate_scene(args.scene, args.pred, protocol, images)
    files = table_files([results])
    if args.grid:
      files["grid.png"] = error_grid(images["gt"], images["preds"], images["names"])
    files["results.json"] = json.dumps(results, indent=1) + "\n"
  files["config.gin"] = gin.operative_config_str()
  info = ({"command": "eval.cli --combine", "inputs": [str(p) for p in args.combine]} if args.combine
          else {"command": "eval.cli", "scene": str(args.scene), "methods": [m for m, _ in args.pred]})
  write_outputs(args.out, files, info)
  print(files["table.md"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
