"""Result tables: per scene and per split group, with mean rows; Markdown, CSV and LaTeX.

Input: one or more results dicts as `eval.cli` writes them (results.json), each for one scene:
  {"scene": {"name", "material_class", ...}, "protocol": {...}, "methods": {method: {"mean":
  {"psnr", "ssim", "lpips"}, ...}}}
The split group of a scene is its material class ("standard", "shiny", ...). Group means
average the per-scene means (every scene weighs the same, as papers report).
Several seeds: a method may carry `"seeds": [{"seed", "psnr", "ssim", "lpips"}, ...]` (its
"mean" then being their mean); with two or more, every cell reads `mean ± sd`, the sample
standard deviation over seeds (of the per-seed group means for a group's mean row, over
the seeds every scene of the group has), and the CSV gets `*_sd` and `seeds` columns.
Tables built from results of different protocols are refused: those numbers do not compare.
"""
import csv
import io
import json
from html import escape

import numpy as np

METRICS = (("psnr", "PSNR", "↑", "{:.2f}"), ("ssim", "SSIM", "↑", "{:.3f}"),
           ("lpips", "LPIPS", "↓", "{:.3f}"))
GROUP_ORDER = ("standard", "shiny")
MEAN = "mean"


def protocol_of(results: list[dict]) -> dict:
  """The one protocol shared by all results (raises ValueError if they differ)."""
  if not results:
    raise ValueError("no results to tabulate")
  first = results[0]["protocol"]
  for r in results[1:]:
    if r["protocol"] != first:
      raise ValueError(
          f"scene {r['scene']['name']!r} was evaluated with protocol "
          f"{r['protocol']['name']!r} {json.dumps(r['protocol'], sort_keys=True)}, scene "
          f"{results[0]['scene']['name']!r} with {first['name']!r}: not comparable in one table")
  return first


def protocol_line(protocol: dict) -> str:
  """One human-readable line naming the protocol and its parameters."""
  keys = ("composite", "background", "align", "quantize_8bit", "psnr_region")
  params = ", ".join(f"{k}={protocol[k]}" for k in keys if k in protocol)
  lp = protocol.get("lpips", {})
  return f"protocol {protocol['name']} ({params}, lpips={lp.get('net', '?')})"


def scene_rows(results: list[dict]) -> list[dict]:
  """Flat rows {group, scene, method, psnr, ssim, lpips, <metric>_sd, seeds} plus one mean
  row per group/method (`seeds`: {metric: {seed: value}}, empty for a single run)."""
  rows = []
  for r in results:
    group = r["scene"].get("material_class") or "unknown"
    for method, res in r["methods"].items():
      seeds = {k: {s["seed"]: s[k] for s in res.get("seeds", []) if s.get(k) is not None}
               for k, *_ in METRICS}
      rows.append(_with_spread({"group": group, "scene": r["scene"]["name"], "method": method,
                                **{k: res["mean"].get(k) for k, *_ in METRICS}}, seeds))
  means = []
  for group in groups_of(rows):
    for method in methods_of(rows):
      members = [x for x in rows if x["group"] == group and x["method"] == method]
      if members:
        means.append(_with_spread({"group": group, "scene": MEAN, "method": method,
                                   **{k: _mean([x[k] for x in members]) for k, *_ in METRICS}},
                                  {k: _seed_means([x["seeds"][k] for x in members]) for k, *_ in METRICS}))
  return rows + means


def _with_spread(row: dict, seeds: dict) -> dict:
  """Adds <metric>_sd (None below two seeds) and the per-seed values."""
  for k, *_ in METRICS:
    values = list(seeds[k].values())
    row[f"{k}_sd"] = float(np.std(values, ddof=1)) if len(values) >= 2 else None
  row["seeds"] = seeds
  return row


def _seed_means(per_scene: list[dict]) -> dict:
  """{seed: mean over scenes} over the seeds every scene has (none if a scene has none)."""
  common = set.intersection(*(set(s) for s in per_scene)) if per_scene else set()
  return {seed: float(np.mean([s[seed] for s in per_scene])) for seed in sorted(common)}


def _mean(values):
  values = [v for v in values if v is not None]
  return float(np.mean(values)) if values else None


def groups_of(rows):
  present = {r["group"] for r in rows}
  return [g for g in GROUP_ORDER if g in present] + sorted(present - set(GROUP_ORDER))


def methods_of(rows):
  seen = []
  for r in rows:
    if r["method"] not in seen:
      seen.append(r["method"])
  return seen


def _fmt(value, fmt, sd=None):
  if value is None:
    return "–"
  return fmt.format(value) + ("" if sd is None else " ± " + fmt.format(sd))


def _cell(row, key, fmt):
  return _fmt(row[key], fmt, row.get(f"{key}_sd"))


def _best(rows, key, arrow):
  vals = [r[key] for r in rows if r[key] is not None]
  if len(vals) < 2:
    return None
  return max(vals) if arrow == "↑" else min(vals)


def _mean_row(rows, group, method):
  return next((r for r in rows if r["group"] == group and r["method"] == method
               and r["scene"] == MEAN), None)


def summary_cells(rows: list[dict], groups, methods,
                  missing: str = "–") -> list[tuple[str, list[tuple[str, bool]]]]:
  """Paper-layout cells: per method, (text, is best in its group) for each group x metric;
  `missing` is the text of a method without results in a group."""
  means = {g: [r for r in rows if r["group"] == g and r["scene"] == MEAN] for g in groups}
  out = []
  for method in methods:
    cells = []
    for g in groups:
      row = _mean_row(rows, g, method)
      for key, _, arrow, fmt in METRICS:
        value = None if row is None else row[key]
        cells.append((missing if value is None else _cell(row, key, fmt),
                      value is not None and value == _best(means[g], key, arrow)))
    out.append((method, cells))
  return out


def markdown(results: list[dict]) -> str:
  """Paper-layout summary (Method | PSNR SSIM LPIPS per group), then per-scene tables."""
  protocol = protocol_of(results)
  rows = scene_rows(results)
  groups, methods = groups_of(rows), methods_of(rows)
  out = [f"_{protocol_line(protocol)}_", ""]
  header = ["Method"] + [f"{g} {name}{arrow}" for g in groups for _, name, arrow, _ in METRICS]
  out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for method, cells in summary_cells(rows, groups, methods):
    out.append("| " + " | ".join([method] + [f"**{t}**" if best else t for t, best in cells]) + " |")
  for g in groups:
    out += ["", f"### {g}", "", "| Scene | Method | PSNR↑ | SSIM↑ | LPIPS↓ |",
            "|---|---|---|---|---|"]
    for r in [r for r in rows if r["group"] == g]:
      scene = "**mean**" if r["scene"] == MEAN else r["scene"]
      out.append(f"| {scene} | {r['method']} | "
                 + " | ".join(_cell(r, k, fmt) for k, _, _, fmt in METRICS) + " |")
  return "\n".join(out) + "\n"


def html(results: list[dict]) -> str:
  """The paper-layout summary and the per-scene rows as HTML tables (best values bold)."""
  protocol = protocol_of(results)
  rows = scene_rows(results)
  groups, methods = groups_of(rows), methods_of(rows)
  head = "".join(f'<th colspan="3">{escape(g)}</th>' for g in groups)
  sub = "".join(f"<th>{name}{arrow}</th>" for _ in groups for _, name, arrow, _ in METRICS)
  out = [f"<p><i>{escape(protocol_line(protocol))}</i></p>", '<table class="summary">',
         f"<tr><th rowspan=\"2\">Method</th>{head}</tr>", f"<tr>{sub}</tr>"]
  for method, cells in summary_cells(rows, groups, methods):
    tds = "".join(f"<td><b>{t}</b></td>" if best else f"<td>{t}</td>" for t, best in cells)
    out.append(f"<tr><td>{escape(method)}</td>{tds}</tr>")
  out += ["</table>", '<table class="scenes">',
          "<tr><th>Group</th><th>Scene</th><th>Method</th><th>PSNR↑</th><th>SSIM↑</th><th>LPIPS↓</th></tr>"]
  for r in rows:
    scene = "<b>mean</b>" if r["scene"] == MEAN else escape(r["scene"])
    tds = "".join(f"<td>{_cell(r, k, fmt)}</td>" for k, _, _, fmt in METRICS)
    out.append(f"<tr><td>{escape(r['group'])}</td><td>{scene}</td><td>{escape(r['method'])}</td>{tds}</tr>")
  out.append("</table>")
  return "\n".join(out) + "\n"


def csv_text(results: list[dict]) -> str:
  """One row per (group, scene, method) and per group mean (scene='mean'); protocol column."""
  protocol = protocol_of(results)
  buf = io.StringIO()
  writer = csv.writer(buf, lineterminator="\n")
  writer.writerow(["group", "scene", "method", "psnr", "ssim", "lpips", "protocol",
                   "protocol_params", "psnr_sd", "ssim_sd", "lpips_sd", "seeds"])
  params = json.dumps(protocol, sort_keys=True)
  num = lambda v: "" if v is None else f"{v:.6g}"  # noqa: E731
  for r in scene_rows(results):
    seeds = sorted(set().union(*(r["seeds"][k] for k, *_ in METRICS)))
    writer.writerow([r["group"], r["scene"], r["method"]] + [num(r[k]) for k, *_ in METRICS]
                    + [protocol["name"], params] + [num(r[f"{k}_sd"]) for k, *_ in METRICS]
                    + [" ".join(map(str, seeds))])
  return buf.getvalue()


_TEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#",
                "$": r"\$", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                "^": r"\textasciicircum{}"}


def _tex_escape(text: str) -> str:
  return "".join(_TEX_SPECIAL.get(ch, ch) for ch in text)


def latex(results: list[dict]) -> str:
  """The paper's table: booktabs, one multicolumn block of PSNR/SSIM/LPIPS per group."""
  protocol = protocol_of(results)
  rows = scene_rows(results)
  groups, methods = groups_of(rows), methods_of(rows)
  cols = "l" + "ccc" * len(groups)
  out = [f"% {protocol_line(protocol)}",
         f"% protocol params: {json.dumps(protocol, sort_keys=True)}",
         r"\begin{tabular}{" + cols + "}", r"\toprule",
         " & ".join([""] + [rf"\multicolumn{{3}}{{c}}{{{_tex_escape(g.capitalize())}}}"
                            for g in groups]) + r" \\"]
  out.append(" ".join(rf"\cmidrule(lr){{{2 + 3 * i}-{4 + 3 * i}}}" for i in range(len(groups))))
  arrows = {"↑": r"$\uparrow$", "↓": r"$\downarrow$"}
  out.append(" & ".join(["Method"] + [f"{name}{arrows[arrow]}" for _ in groups
                                      for _, name, arrow, _ in METRICS]) + r" \\")
  out.append(r"\midrule")
  def tex(text):  # mean ± sd -> mean with a small \pm sd
    mean, sep, sd = text.partition(" ± ")
    return mean + (rf"{{\scriptsize$\pm${sd}}}" if sep else "")
  for method, cells in summary_cells(rows, groups, methods, missing="--"):
    texts = [_tex_escape(method)] + [rf"\textbf{{{tex(t)}}}" if best else tex(t) for t, best in cells]
    out.append(" & ".join(texts) + r" \\")
  out += [r"\bottomrule", r"\end{tabular}"]
  return "\n".join(out) + "\n"
