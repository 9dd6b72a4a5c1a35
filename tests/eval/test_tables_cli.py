"""Tables (layout, means, protocol guard) and the eval CLI end to end, including bad input."""
import csv
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio

from eval import cli, imageio, tables
from eval import scene as scene_lib
from eval import toy_scene

PROTO = {"name": "full", "composite": False, "align": "none", "lpips": {"net": "alex"}}


def fake_results(scene, group, methods, protocol=PROTO):
  return {"scene": {"name": scene, "material_class": group}, "protocol": protocol,
          "methods": {m: {"mean": dict(zip(("psnr", "ssim", "lpips"), v))}
                      for m, v in methods.items()}}


@pytest.fixture(scope="module")
def three_scenes():
  return [fake_results("chair", "standard", {"ours": (30.0, 0.90, 0.10), "base": (28.0, 0.80, 0.20)}),
          fake_results("lego", "standard", {"ours": (32.0, 0.94, 0.06), "base": (27.0, 0.84, 0.10)}),
          fake_results("teapot", "shiny", {"ours": (25.0, 0.70, 0.30), "base": (26.0, 0.75, 0.25)})]


def seeded(scene, group, per_seed):
  """Results of one method over seeds: per_seed = {seed: (psnr, ssim, lpips)}."""
  seeds = [{"seed": k, **dict(zip(("psnr", "ssim", "lpips"), v))} for k, v in per_seed.items()]
  mean = {m: float(np.mean([s[m] for s in seeds])) for m in ("psnr", "ssim", "lpips")}
  return {"scene": {"name": scene, "material_class": group}, "protocol": PROTO,
          "methods": {"ours": {"mean": mean, "seeds": seeds}}}


def test_spread_over_seeds():
  # Group mean per seed: seed 0 (30+20)/2 = 25, seed 1 (32+24)/2 = 28 -> 26.5 ± sd(25, 28).
  results = [seeded("a", "shiny", {0: (30.0, 0.9, 0.1), 1: (32.0, 0.9, 0.1)}),
             seeded("b", "shiny", {0: (20.0, 0.5, 0.3), 1: (24.0, 0.7, 0.3)})]
  group_sd = float(np.std([25.0, 28.0], ddof=1))
  md = tables.markdown(results)
  assert f"| ours | 26.50 ± {group_sd:.2f} | 0.750 ± 0.071 | 0.200 ± 0.000 |" in md
  assert f"| a | ours | 31.00 ± {np.std([30, 32], ddof=1):.2f} |" in md
  rows = {(r["scene"], r["method"]): r for r in csv.DictReader(io.StringIO(tables.csv_text(results)))}
  assert float(rows[("mean", "ours")]["psnr_sd"]) == pytest.approx(group_sd)
  assert rows[("b", "ours")]["seeds"] == "0 1"
  assert rf"26.50{{\scriptsize$\pm${group_sd:.2f}}}" in tables.latex(results)
  # One seed, or no seeds at all: plain means, no spread.
  single = [seeded("a", "shiny", {0: (30.0, 0.9, 0.1)})]
  assert "±" not in tables.markdown(single) and "| ours | 30.00 |" in tables.markdown(single)


def test_group_means_and_csv(three_scenes):
  rows = list(csv.DictReader(io.StringIO(tables.csv_text(three_scenes))))
  by_key = {(r["group"], r["scene"], r["method"]): r for r in rows}
  assert len(rows) == 6 + 4
  mean = by_key[("standard", "mean", "ours")]
  assert float(mean["psnr"]) == pytest.approx(31.0)
  assert float(mean["ssim"]) == pytest.approx(0.92)
  assert float(mean["lpips"]) == pytest.approx(0.08)
  assert float(by_key[("shiny", "mean", "base")]["psnr"]) == pytest.approx(26.0)
  assert all(r["protocol"] == "full" for r in rows)
  assert json.loads(rows[0]["protocol_params"]) == PROTO


def test_markdown_paper_layout(three_scenes):
  md = tables.markdown(three_scenes)
  lines = md.splitlines()
  assert "protocol full" in lines[0]
  header = next(l for l in lines if l.startswith("| Method"))
  assert header == ("| Method | standard PSNR↑ | standard SSIM↑ | standard LPIPS↓ | shiny PSNR↑ "
                    "| shiny SSIM↑ | shiny LPIPS↓ |")
  ours = next(l for l in lines if l.startswith("| ours"))
  assert ours == "| ours | **31.00** | **0.920** | **0.080** | 25.00 | 0.700 | 0.300 |"
  base = next(l for l in lines if l.startswith("| base"))
  assert "**26.00**" in base and "**0.250**" in base  # best per column, lower LPIPS wins
  assert "| lego | base | 27.00 | 0.840 | 0.100 |" in md
  assert "| **mean** | base | 27.50 | 0.820 | 0.150 |" in md


def test_latex_layout(three_scenes):
  tex = tables.latex(three_scenes)
  assert r"\multicolumn{3}{c}{Standard} & \multicolumn{3}{c}{Shiny}" in tex
  assert r"\cmidrule(lr){2-4} \cmidrule(lr){5-7}" in tex
  assert r"ours & \textbf{31.00} & \textbf{0.920} & \textbf{0.080} & 25.00 & 0.700 & 0.300 \\" in tex
  assert tex.startswith("% protocol full")
  assert tables._tex_escape("a_b&c%") == r"a\_b\&c\%"


def test_mixed_protocols_refused(three_scenes):
  other = fake_results("x", "shiny", {"ours": (1, 1, 1)}, {**PROTO, "name": "illuminerf"})
  with pytest.raises(ValueError, match="not comparable"):
    tables.markdown(three_scenes + [other])


# ------------------------------------------------------------------------------------ CLI

@pytest.fixture(scope="module")
def toy(tmp_path_factory):
  root = tmp_path_factory.mktemp("toy")
  toy_scene.write_toy_scene(root / "scene", num_train=2, num_test=3, size=32)
  gt = scene_lib.load_split(scene_lib.load_scene(root / "scene"), "test", color_space="srgb")
  rng = np.random.default_rng(0)
  for method, noise in (("good", 0.01), ("bad", 0.08)):
    for name, img in zip(gt.names, gt.images):
      imageio.write_png(root / method / f"{name}.png", np.clip(img + rng.normal(0, noise, img.shape), 0, 1))
  return root, gt


def run_cli(*args):
  return cli.main([str(a) for a in args])


def test_cli_writes_results_and_tables(toy, capsys):
  root, gt = toy
  out = root / "out"
  rc = run_cli("--scene", root / "scene", "--pred", f"good={root / 'good'}",
               "--pred", f"bad={root / 'bad'}", "--out", out, "--protocol", "full")
  assert rc == 0
  assert sorted(os.listdir(out)) == ["config.gin", "eval_info.json", "grid.png", "results.json", "table.csv",
                                     "table.md", "table.tex"]
  grid = imageio.read_image(out / "grid.png")
  assert grid.shape[0] > 100 and grid.shape[1] > grid.shape[0]  # 3 rows x 5 panels
  res = json.loads((out / "results.json").read_text())
  assert res["protocol"]["name"] == "full" and res["scene"]["material_class"] == "standard"
  # independent check: skimage PSNR of the files as written (8-bit, so rounding is a no-op)
  for method in ("good", "bad"):
    per_image = res["methods"][method]["per_image"]
    assert [r["name"] for r in per_image] == gt.names
    for r in per_image:
      pred = imageio.read_image(root / method / f"{r['name']}.png")[..., :3]
      ref = gt.images[gt.names.index(r["name"])]
      assert r["psnr"] == pytest.approx(
          peak_signal_noise_ratio(ref.astype(np.float64), pred.astype(np.float64), data_range=1.0),
          abs=1e-3)
  assert res["methods"]["good"]["mean"]["psnr"] > res["methods"]["bad"]["mean"]["psnr"] + 10
  assert "| good |" in capsys.readouterr().out
  # a second scene's results combine into one table
  combined = root / "combined"
  assert run_cli("--combine", out / "results.json", out / "results.json", "--out", combined) == 0
  assert "| **mean** | good |" in (combined / "table.md").read_text()
  assert json.loads((combined / "eval_info.json").read_text())["inputs"] == [str(out / "results.json")] * 2


def test_a_method_name_or_a_folder_may_hold_an_equals_sign(toy, tmp_path, capsys):
  # Table 3's rows are 'ours, N = 1' ...; a folder may be called 'lr=1e-3'. The split taken is
  # the one whose folder exists; with none, the error names the folder after the first '='.
  root, _ = toy
  odd = tmp_path / "lr=1e-3"
  odd.symlink_to(root / "good", target_is_directory=True)
  out = tmp_path / "out"
  assert run_cli("--scene", root / "scene", "--pred", f"ours, N = 1={root / 'good'}",
                 "--pred", f"base={odd}", "--out", out, "--protocol", "full") == 0
  methods = json.loads((out / "results.json").read_text())["methods"]
  assert methods["ours, N = 1"]["predictions"] == str(root / "good")
  assert methods["base"]["predictions"] == str(odd)
  assert methods["ours, N = 1"]["mean"] == methods["base"]["mean"]  # the same images, by both names
  assert run_cli("--scene", root / "scene", "--pred", f"ours, N = 1={tmp_path / 'none'}",
                 "--out", tmp_path / "o2") == 2
  assert f"{tmp_path / 'none'}: prediction folder does not exist" in capsys.readouterr().err


def test_cli_reruns_into_its_own_output_and_writes_into_others_only_when_told(toy, tmp_path, capsys):
  root, _ = toy
  args = ["--scene", root / "scene", "--pred", f"good={root / 'good'}", "--no-grid"]
  out = tmp_path / "out"
  assert run_cli(*args, "--out", out) == 0 and run_cli(*args, "--out", out) == 0  # a rerun: its own folder
  legacy = tmp_path / "legacy"  # an output from before eval_info.json: results.json marks it
  assert run_cli(*args, "--out", legacy) == 0
  (legacy / "eval_info.json").unlink()
  assert run_cli(*args, "--out", legacy) == 0
  theirs = tmp_path / "theirs"
  theirs.mkdir()
  (theirs / "table.md").write_text("their table")
  assert run_cli(*args, "--out", theirs) == 2
  assert f"{theirs}: output folder exists and is not an output of this command" in capsys.readouterr().err
  assert os.listdir(theirs) == ["table.md"] and (theirs / "table.md").read_text() == "their table"
  assert run_cli(*args, "--out", theirs, "--overwrite") == 0  # told: writes into it
  assert (theirs / "results.json").is_file() and "| good |" in (theirs / "table.md").read_text()


def test_cli_illuminerf_protocol_is_recorded(toy):
  root, _ = toy
  out = root / "out_illum"
  assert run_cli("--scene", root / "scene", "--pred", f"good={root / 'good'}", "--out", out,
                 "--gin_file", "gin_configs/eval/illuminerf_robust.gin") == 0
  res = json.loads((out / "results.json").read_text())
  assert res["protocol"]["name"] == "illuminerf" and res["protocol"]["align"] == "robust"
  assert len(res["methods"]["good"]["per_image"][0]["scale"]) == 3
  assert "protocol illuminerf" in (out / "table.md").read_text()
  assert "make_protocol.align = 'robust'" in (out / "config.gin").read_text()


def _bad_case(tmp_path, toy, mutate):
  root, gt = toy
  pred = tmp_path / "pred"
  pred.mkdir()
  for name in gt.names:
    (pred / f"{name}.png").write_bytes((root / "good" / f"{name}.png").read_bytes())
  mutate(pred, gt.names)
  out = tmp_path / "out"
  return run_cli("--scene", root / "scene", "--pred", f"m={pred}", "--out", out), out, pred


def _expect_error(capsys, rc, out, *fragments):
  err = capsys.readouterr().err
  assert rc == 2, err
  for f in fragments:
    assert f in err, err
  assert not out.exists() or os.listdir(out) == []  # nothing half-written, no temp files


def test_cli_missing_prediction(tmp_path, toy, capsys):
  rc, out, pred = _bad_case(tmp_path, toy, lambda p, n: (p / f"{n[1]}.png").unlink())
  _expect_error(capsys, rc, out, str(pred / "test_001.png"), "missing")


def test_cli_count_differs(tmp_path, toy, capsys):
  def extra(p, names):
    (p / "test_999.png").write_bytes((p / f"{names[0]}.png").read_bytes())
  rc, out, pred = _bad_case(tmp_path, toy, extra)
  _expect_error(capsys, rc, out, str(pred), "4 predicted images for 3 test frames", "test_999")


def test_cli_size_differs(tmp_path, toy, capsys):
  def shrink(p, names):
    imageio.write_png(p / f"{names[2]}.png", np.zeros((32, 31, 3), np.float32))
  rc, out, pred = _bad_case(tmp_path, toy, shrink)
  _expect_error(capsys, rc, out, str(pred / "test_002.png"), "31x32", "32x32")


def test_cli_non_finite_prediction(tmp_path, toy, capsys):
  def nan_exr(p, names):
    (p / f"{names[0]}.png").unlink()
    img = np.full((32, 32, 3), 0.5, np.float32)
    img[4, 4, 1] = np.nan
    _write_raw_exr(p / f"{names[0]}.exr", img)
  rc, out, pred = _bad_case(tmp_path, toy, nan_exr)
  _expect_error(capsys, rc, out, str(pred / "test_000.exr"), "NaN or infinite")


def _write_raw_exr(path, img):
  # imageio.write_exr refuses non-finite pixels (rightly); bypass it to make the bad file.
  imageio._write(path, img, "float")


def test_cli_corrupt_prediction_and_missing_folder(tmp_path, toy, capsys):
  rc, out, pred = _bad_case(tmp_path, toy,
                            lambda p, n: (p / f"{n[0]}.png").write_bytes(b"\x89PNG broken"))
  _expect_error(capsys, rc, out, str(pred / "test_000.png"))
  root, _ = toy
  rc = run_cli("--scene", root / "scene", "--pred", f"m={tmp_path / 'nope'}", "--out", out)
  _expect_error(capsys, rc, out, str(tmp_path / "nope"), "does not exist")


def test_cli_exr_prediction_is_linear(tmp_path, toy):
  """An EXR prediction is linear: converted to sRGB it must score like the sRGB PNG it encodes."""
  root, gt = toy
  def to_exr(p, names):
    png = p / f"{names[0]}.png"
    srgb = imageio.read_image(png)[..., :3]
    imageio.write_exr(p / f"{names[0]}.exr", imageio.srgb_to_linear(srgb))
    png.unlink()
  rc, out, _ = _bad_case(tmp_path, toy, to_exr)
  assert rc == 0
  res = json.loads((out / "results.json").read_text())["methods"]["m"]["per_image"]
  assert run_cli("--scene", root / "scene", "--pred", f"good={root / 'good'}",
                 "--out", tmp_path / "ref") == 0
  ref = json.loads((tmp_path / "ref" / "results.json").read_text())["methods"]["good"]["per_image"]
  # half-float EXR storage then 8-bit rounding: equal up to a few flipped levels
  assert abs(res[0]["psnr"] - ref[0]["psnr"]) < 0.5
  assert res[1]["psnr"] == pytest.approx(ref[1]["psnr"], abs=1e-6)


def test_cli_failure_keeps_previous_results(tmp_path, toy, capsys, monkeypatch):
  root, _ = toy
  out = tmp_path / "out"
  args = ("--scene", root / "scene", "--pred", f"good={root / 'good'}", "--out", out)
  assert run_cli(*args) == 0
  before = (out / "results.json").read_text()
  monkeypatch.setattr(tables, "latex", lambda results: 1 / 0)  # a crash while rendering
  with pytest.raises(ZeroDivisionError):
    run_cli(*args)
  assert (out / "results.json").read_text() == before
  assert not [n for n in os.listdir(out) if n.startswith(".")]


def test_module_entry_point_help():
  proc = subprocess.run([sys.executable, "-m", "eval.cli", "--help"], capture_output=True,
                        text=True, timeout=120)
  assert proc.returncode == 0 and "METHOD=DIR" in proc.stdout and "--protocol" in proc.stdout
