"""HTML report: the tables carry the same numbers (best bold) as the results, figures are
embedded byte for byte, and bad inputs name the file and write nothing."""
import base64
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from eval import imageio, report
from eval.errors import InputError

PROTO = {"name": "full", "composite": False, "align": "none", "lpips": {"net": "alex"}}


def fake_results(scene, group, methods):
  return {"scene": {"name": scene, "material_class": group}, "protocol": PROTO,
          "methods": {m: {"mean": dict(zip(("psnr", "ssim", "lpips"), v))} for m, v in methods.items()}}


class Cells(HTMLParser):
  """Rows of <td> texts per table, with a bold flag; and the <img> sources."""

  def __init__(self):
    super().__init__()
    self.tables, self.images, self._bold, self._cell = [], [], False, None

  def handle_starttag(self, tag, attrs):
    if tag == "table":
      self.tables.append([])
    elif tag == "tr":
      self.tables[-1].append([])
    elif tag == "td":
      self._cell = ["", False]
    elif tag == "b":
      self._bold = True
    elif tag == "img":
      self.images.append(dict(attrs)["src"])

  def handle_endtag(self, tag):
    if tag == "td":
      self.tables[-1][-1].append(tuple(self._cell))
      self._cell = None
    elif tag == "b":
      self._bold = False

  def handle_data(self, data):
    if self._cell is not None:
      self._cell[0] += data
      self._cell[1] |= self._bold


def test_report_tables_and_embedded_figure(tmp_path):
  results = [fake_results("chair", "standard", {"ours": (30.0, 0.90, 0.10), "base": (28.0, 0.80, 0.20)}),
             fake_results("lego", "standard", {"ours": (32.0, 0.94, 0.06), "base": (27.0, 0.84, 0.10)})]
  png = tmp_path / "grid.png"
  imageio.write_png(png, np.random.default_rng(0).random((8, 8, 3)).astype(np.float32))
  out = tmp_path / "r" / "report.html"
  report.write_report(out, "demo <run>", results, figures=[("grid & more", png)], notes=["a note"])
  text = out.read_text()
  assert "<title>demo &lt;run&gt;</title>" in text and "grid &amp; more" in text
  page = Cells()
  page.feed(text)
  summary = [r for r in page.tables[0] if r]
  # Means computed here: ours (31, .92, .08), base (27.5, .82, .15); all of ours' are best.
  assert summary[0] == [("ours", False), ("31.00", True), ("0.920", True), ("0.080", True)]
  assert summary[1] == [("base", False), ("27.50", False), ("0.820", False), ("0.150", False)]
  scene_rows = [[t for t, _ in r] for r in page.tables[1] if r]
  assert ["standard", "lego", "base", "27.00", "0.840", "0.100"] in scene_rows
  assert ["standard", "mean", "ours", "31.00", "0.920", "0.080"] in scene_rows
  src = page.images[0]
  assert src.startswith("data:image/png;base64,")
  assert base64.b64decode(src.split(",", 1)[1]) == png.read_bytes()


def test_report_bad_figure_names_the_file_and_writes_nothing(tmp_path, capsys):
  out = tmp_path / "report.html"
  missing = tmp_path / "nope.png"
  with pytest.raises(InputError, match=re.escape(str(missing))):
    report.write_report(out, "t", [], figures=[("x", missing)])
  assert not out.exists()
  (tmp_path / "f.txt").write_text("x")
  assert report.main(["--figure", f"cap={tmp_path / 'f.txt'}", "--out", str(out)]) == 2
  assert "f.txt" in capsys.readouterr().err and not out.exists()
  assert report.main(["--results", str(tmp_path / "none.json"), "--out", str(out)]) == 2
  assert not out.exists()


def test_written_files_get_the_umask_mode_not_owner_only(tmp_path):
  import os
  from eval.atomic import atomic_write_text
  mask = os.umask(0o022)
  try:
    atomic_write_text(tmp_path / "a.txt", "x")
  finally:
    os.umask(mask)
  assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
