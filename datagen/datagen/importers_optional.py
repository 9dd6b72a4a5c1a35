"""Optional importers of real assets that ship inside registry packages.

Neither runs in the default tests unless its package is present; both are
documented steps in docs/datagen.md.

1. Meshes from the `pybullet` wheel (PyPI; its `pybullet_data` folder):
     pip install pybullet==3.2.7
   Mesh licences: pybullet is zlib; its data folder holds e.g. the duck
   (`duck.obj`, from the COLLADA sample models), the teddy bear, the Stanford
   bunny (`bunny.obj`; Stanford 3D Scanning Repository terms: research use,
   credit Stanford), and `random_urdfs/<nnn>/<nnn>.obj`, 1,000 procedural
   objects (zlib). Use with `SceneConfig.asset = "<path>"` or `pybullet_meshes()`.

2. HDRIs from the npm package `@pmndrs/assets` (CC0, Poly Haven), which stores
   18 equirectangular 512x256 EXRs as base64 inside `hdri/*.exr.js`:
     npm pack @pmndrs/assets@1.7.0 && tar xzf pmndrs-assets-1.7.0.tgz   # -> package/
     python -m datagen.importers_optional pmndrs package/ lights/pmndrs
   then `SceneConfig.lights = ("lights/pmndrs",)` (a folder of maps).
"""
from __future__ import annotations

import argparse
import base64
import re
import sys
import tempfile
from pathlib import Path

from datagen import envmaps
from eval import imageio
from eval.errors import InputError

_BASE64 = re.compile(r"base64,([A-Za-z0-9+/=\s]+)")


def pybullet_data_dir() -> Path | None:
  try:
    import pybullet_data  # noqa: PLC0415
  except ImportError:
    return None
  return Path(pybullet_data.getDataPath())


def pybullet_meshes(limit: int | None = None) -> list[Path]:
  """OBJ meshes inside pybullet_data (named objects first, then random_urdfs)."""
  root = pybullet_data_dir()
  if root is None:
    raise ImportError("pybullet is not installed: pip install pybullet==3.2.7 (see datagen.importers_optional)")
  named = sorted(p for p in root.glob("*.obj"))
  procedural = sorted(root.glob("random_urdfs/*/*.obj"))
  out = named + procedural
  return out[:limit] if limit else out


def decode_exr_js(js_path, out_path) -> Path:
  """One `@pmndrs/assets` hdri/*.exr.js -> a validated EXR file (atomic).

  Negative texels (resampling ringing in some of these maps) are clamped to 0
  with a warning naming the file (envmaps.validate's clamp_negative); NaN and
  infinite texels are refused.
  """
  js_path = Path(js_path)
  try:
    text = js_path.read_text()
  except (OSError, UnicodeDecodeError) as e:
    raise InputError(js_path, f"cannot read ({e})") from None
  match = _BASE64.search(text)
  if match is None:
    raise InputError(js_path, "no base64 payload found (expected a data URL with ';base64,')")
  try:
    payload = base64.b64decode("".join(match.group(1).split()), validate=True)
  except ValueError as e:
    raise InputError(js_path, f"bad base64 payload ({e})") from None
  if not payload.startswith(b"\x76\x2f\x31\x01"):
    raise InputError(js_path, "payload is not an OpenEXR file (bad magic number)")
  with tempfile.TemporaryDirectory() as tmp:
    raw = Path(tmp) / "map.exr"
    raw.write_bytes(payload)
    env = envmaps.validate(imageio.read_image(raw), js_path, clamp_negative=True)
  out_path = Path(out_path)
  envmaps.save_envmap(out_path, env)
  return out_path


def import_pmndrs(package_dir, out_dir) -> list[Path]:
  """Decodes every hdri/*.exr.js under an unpacked @pmndrs/assets package."""
  files = sorted(Path(package_dir).glob("**/hdri/*.exr.js"))
  if not files:
    raise InputError(package_dir, "no hdri/*.exr.js files (unpack the npm tarball first)")
  return [decode_exr_js(f, Path(out_dir) / f.name.replace(".exr.js", ".exr")) for f in files]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description="Optional asset importers (see the module docstring).")
  sub = p.add_subparsers(dest="cmd", required=True)
  q = sub.add_parser("pmndrs", help="decode @pmndrs/assets HDRIs to EXR")
  q.add_argument("package_dir")
  q.add_argument("out_dir")
  sub.add_parser("pybullet", help="list pybullet_data meshes")
  args = p.parse_args(argv)
  if args.cmd == "pmndrs":
    for path in import_pmndrs(args.package_dir, args.out_dir):
      print(path)
  else:
    for path in pybullet_meshes():
      print(path)
  return 0


if __name__ == "__main__":
  sys.exit(main())
