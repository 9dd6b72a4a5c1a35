"""Self-contained HTML reports: eval's tables plus figures, one file to open or mail.

  python -m eval.report --results OUT/results.json [OUT2/results.json ...] \
      [--figure "caption=path.png" ...] [--note "text" ...] --title "..." --out report.html

Figures (PNG, JPEG or GIF) are embedded as data URIs, so the page needs nothing beside it.
Results files are eval.cli's results.json (validated); tables are eval.tables.html. The
file is written atomically.
"""
from __future__ import annotations

import argparse
import base64
import datetime
import sys
from html import escape
from pathlib import Path

from eval import tables
from eval.atomic import atomic_write_text
from eval.errors import InputError

MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif"}
VIDEO_MIME = {".webm": "video/webm", ".mp4": "video/mp4"}
STYLE = """body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0}video{width:320px;max-width:100%;image-rendering:pixelated}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}figure{margin:1.5em 0}img{max-width:100%}
figcaption{font-size:90%;color:#555}.note{background:#f5f5f5;padding:.5em 1em;white-space:pre-wrap}"""


def data_uri(path, mimes: dict) -> str:
  """The file as a data: URI (InputError if unreadable or of a suffix not in `mimes`)."""
  path = Path(path)
  mime = mimes.get(path.suffix.lower())
  if mime is None:
    raise InputError(path, f"must be one of {sorted(mimes)}, got {path.suffix!r}")
  try:
    data = path.read_bytes()
  except OSError as e:
    raise InputError(path, f"cannot read ({e.strerror or e})") from None
  return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def figure_html(caption: str, path) -> str:
  """An <figure> with the image embedded (InputError if unreadable or not an image)."""
  uri = data_uri(path, MIME)
  return (f'<figure><img src="{uri}" alt="{escape(caption)}">'
          f"<figcaption>{escape(caption)}</figcaption></figure>")


def video_html(caption: str, path) -> str:
  """A looping <video> with the file embedded (WebM plays in every browser; MP4 where H.264 does)."""
  uri = data_uri(path, VIDEO_MIME)
  return (f'<figure><video src="{uri}" controls loop muted autoplay playsinline></video>'
          f"<figcaption>{escape(caption)}</figcaption></figure>")


def report_html(title: str, results: list[dict], figures=(), notes=(), sections=(), videos=()) -> str:
  """The page: title, notes, the tables, extra sections (heading, HTML the caller escaped),
  the figures, then the videos."""
  stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  parts = [f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{escape(title)}</title>",
           f"<style>{STYLE}</style></head><body>", f"<h1>{escape(title)}</h1>",
           f"<p><small>written {stamp}</small></p>"]
  parts += [f'<div class="note">{escape(n)}</div>' for n in notes]
  if results:
    parts += ["<h2>Test views</h2>", tables.html(results)]
  for heading, body in sections:
    parts += [f"<h2>{escape(heading)}</h2>", body]
  if figures:
    parts.append("<h2>Figures</h2>")
    parts += [figure_html(caption, path) for caption, path in figures]
  if videos:
    parts.append("<h2>Videos</h2>")
    parts += [video_html(caption, path) for caption, path in videos]
  parts.append("</body></html>")
  return "\n".join(parts) + "\n"


def write_report(out, title: str, results: list[dict], figures=(), notes=(), sections=(), videos=()) -> Path:
  """Builds the page (every input checked first) and writes it atomically; returns its path."""
  text = report_html(title, results, figures, notes, sections, videos)
  atomic_write_text(out, text)
  return Path(out)


def parse_figure(spec: str) -> tuple[str, Path]:
  caption, sep, path = spec.rpartition("=")
  if not sep or not caption or not path:
    raise InputError(spec, "a figure is given as CAPTION=PATH")
  return caption, Path(path)


def main(argv=None) -> int:
  from eval.cli import load_results
  p = argparse.ArgumentParser(prog="python -m eval.report", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--results", nargs="*", default=[], help="eval.cli results.json files")
  p.add_argument("--figure", action="append", default=[], help="CAPTION=PATH (repeatable)")
  p.add_argument("--note", action="append", default=[], help="a paragraph of text (repeatable)")
  p.add_argument("--title", default="report")
  p.add_argument("--out", required=True, help="the .html file to write")
  a = p.parse_args(argv)
  try:
    results = [load_results(r) for r in a.results]
    figures = [parse_figure(f) for f in a.figure]
    print(f"wrote {write_report(a.out, a.title, results, figures, a.note)}")
  except (InputError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
