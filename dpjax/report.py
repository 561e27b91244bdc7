"""Reports of a grid of runs or of an evaluation-time sweep: CSV, Markdown and PNG plots.

    python -m dpjax.report runs/grid_pusht [--out=runs/grid_pusht/report]
    python -m dpjax.report runs/pusht/sweep

DIR is either
  a grid  (DIR/manifest.json from launch/grid.py: {"name", "spec", "axes": {axis: [values]},
          "runs": [{"name", "overrides": {flag: value}, "workdir", "eval_dir", ...}]}, each run's
          results in EVAL_DIR/eval.json["summary"]); or
  a sweep (DIR/sweep.json from dpjax.sweep).

Grids: runs are grouped by every axis except `seed`; each group's row holds mean and std over its
seeds of success_rate, mean_max_coverage, smoothness and the batch-1 chunk latency (latency_ms
from the run's eval summary, else from a sweep.json beside the run for the same sampler / steps /
n_action / timestep spacing, else none). std is the SAMPLE standard deviation over seeds (ddof=1,
the spread a new seed would show); with one seed it is undefined and left empty. A run without
results is listed as missing (with the reason) and counts in no mean, so a group's `n_seeds` says
what its mean rests on. "Best setting" takes the highest success / coverage and the lowest
smoothness (mean squared change between consecutive actions: lower is smoother) and latency; ties
go to the first group in table order.
Plots (matplotlib, extra `dpjax[plots]`): success vs each swept axis among num_inference_steps,
n_action, n_obs and num_train_timesteps, averaged over the other axes per seed, with error bars
= std over seeds of those per-seed averages; an axis coupled with one its value does not
determine (beta_schedule cosine and linear both at num_train_timesteps 100) gets one line per
value of that partner. Sweeps: success and latency vs inference steps, one
line per sampler and action horizon (and timestep spacing: a column and a line split of their
own where any point's spacing is not 'leading' or a flow sweep's 'uniform'; points without one,
written before spacings were swept, count as 'leading').

Writes OUT/report.csv, OUT/report.md and OUT/*.png (default OUT: DIR/report); prints the table.
"""
from __future__ import annotations

import csv
import json
import math
import os

from absl import app, flags

from dpjax import cli

FLAGS = flags.FLAGS

# (summary key, column title, +1 = higher is better / -1 = lower is better)
METRICS = [("success_rate", "success", +1), ("mean_max_coverage", "mean max coverage", +1),
           ("smoothness", "smoothness", -1), ("latency_ms", "chunk ms", -1)]
PLOT_AXES = {"num_inference_steps": "inference steps", "n_action": "action horizon (n_action)",
             "n_obs": "observation horizon (n_obs)",
             "num_train_timesteps": "diffusion steps (num_train_timesteps)"}


def define_flags():
  """The CLI flags; defined only when run as a program, so importing this module is free."""
  flags.DEFINE_string("out", "", "output directory (default: DIR/report)")


class ReportError(ValueError):
  """The directory is neither a readable grid nor a readable sweep."""


# ============================================================================ statistics
def mean_std(values) -> tuple[float | None, float | None]:
  """(mean, sample std with ddof=1); std is None for one value, both None for none."""
  values = [float(v) for v in values]
  if not values:
    return None, None
  m = sum(values) / len(values)
  if len(values) < 2:
    return m, None
  return m, math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def _fmt(m, s=None, digits=3) -> str:
  if m is None:
    return "—"
  return f"{m:.{digits}f}" if s is None else f"{m:.{digits}f} ± {s:.{digits}f}"


def read_json_quiet(path: str):
  """The JSON at `path`, or None where it is missing or unreadable."""
  try:
    return _read_json(path)
  except (OSError, ValueError):
    return None


def _read_json(path: str):
  with open(path) as f:
    return json.load(f)


# ============================================================================ grids
def reroot(path: str, recorded_base: str | None, base: str) -> str:
  """An absolute path under the grid directory a manifest was written in (`recorded_base`),
  re-rooted at `base` when it is not there any more: a grid copied off the machine that ran it
  (a cluster, a GPU box) still reports and shows its status. Other paths are returned as they
  are."""
  if recorded_base and os.path.isabs(path) and not os.path.exists(path):
    rel = os.path.relpath(path, recorded_base)
    if not rel.startswith(os.pardir):
      return os.path.join(base, rel)
  return path


def _resolve(path: str, base: str, recorded_base: str | None = None) -> str:
  """Manifest paths are absolute (re-rooted, see `reroot`), or relative to the grid directory
  (else to the cwd)."""
  if os.path.isabs(path):
    return reroot(path, recorded_base, base)
  cand = os.path.join(base, path)
  if os.path.exists(cand) or not os.path.exists(os.path.abspath(path)):
    return cand  # a missing run is reported where the grid says it should be
  return os.path.abspath(path)


def _sweep_latency(run: dict, summary: dict, base: str,
                   recorded_base: str | None = None) -> float | None:
  """latency_ms of the matching point of a sweep.json next to the run, if there is one."""
  setting = {k: summary.get(k, run.get("overrides", {}).get(k))
             for k in ("sampler", "num_inference_steps", "n_action")}
  # Summaries and sweep points written before spacings existed ran with 'leading'.
  spacing = str(summary.get("timestep_spacing") or run.get("overrides", {}).get(
      "timestep_spacing") or "leading")
  dirs = []
  for key in ("eval_dir", "workdir"):
    if run.get(key):
      d = _resolve(run[key], base, recorded_base)
      dirs += [d, os.path.join(d, "sweep"), os.path.join(os.path.dirname(d), "sweep")]
  for d in dirs:
    path = os.path.join(d, "sweep.json")
    if not os.path.isfile(path):
      continue
    try:
      points = _read_json(path).get("points", [])
    except (OSError, ValueError):
      continue
    for p in points:
      if (all(v is not None and str(p.get(k)) == str(v) for k, v in setting.items())
          and _spacing(p) == spacing):
        return p.get("latency_ms")
  return None


def eval_settings(run: dict) -> list[str] | None:
  """What a run's evaluation measures (episodes, flags, last or best checkpoint), without the
  paths and interpreter that differ between machines: an eval.json written under other settings
  (the spec's eval changed, then adopted with --force) is stale. launch/grid.py records them in
  the run's status.json when it finishes."""
  if not run.get("eval_cmd"):
    return None
  args = list(run["eval_cmd"][3:])  # after python -m dpjax.eval
  ckpt = next((a for a in args if a.startswith("--checkpoint=")), "--checkpoint=")
  which = "last" if os.path.basename(os.path.normpath(ckpt.split("=", 1)[1])) == "checkpoints" \
      else "best"
  return [f"checkpoint={which}"] + [a for a in args
                                    if not a.startswith(("--checkpoint=", "--out="))]


def eval_is_current(run: dict, record: dict) -> bool:
  """Whether the evaluation a run's status record describes used the run's eval settings (a
  record from before settings were recorded counts as current)."""
  return record.get("eval_settings", eval_settings(run)) == eval_settings(run)


def load_grid(grid_dir: str) -> dict:
  """The manifest with each run's summary (None plus a reason where results are missing)."""
  try:
    manifest = _read_json(os.path.join(grid_dir, "manifest.json"))
  except (OSError, ValueError) as e:
    raise ReportError(f"cannot read {grid_dir}/manifest.json ({e})")
  if (not isinstance(manifest, dict) or not isinstance(manifest.get("runs"), list)
      or not isinstance(manifest.get("axes"), dict)
      or not all(isinstance(r, dict) for r in manifest["runs"])):
    raise ReportError(f"{grid_dir}/manifest.json has no 'runs' list or 'axes' dict")
  recorded = manifest.get("grid_dir")
  runs = []
  for i, run in enumerate(manifest["runs"]):
    name = run.get("name", f"run {i}")
    entry = dict(name=name, overrides=dict(run.get("overrides", {})), summary=None, reason=None)
    if not run.get("eval_dir"):
      entry["reason"] = "no eval_dir in the manifest"
    else:
      path = os.path.join(_resolve(run["eval_dir"], grid_dir, recorded), "eval.json")
      try:
        summary = _read_json(path).get("summary")
        if not isinstance(summary, dict):
          entry["reason"] = f"{path} has no summary"
        else:
          if summary.get("latency_ms") is None:
            lat = _sweep_latency(run, summary, grid_dir, recorded)
            summary = dict(summary, latency_ms=lat) if lat is not None else summary
          entry["summary"] = summary
          rec = run.get("workdir") and read_json_quiet(os.path.join(
              _resolve(run["workdir"], grid_dir, recorded), "status.json")) or {}
          if not eval_is_current(run, rec):
            entry["summary"] = None
            entry["reason"] = (f"{path} was written with other eval settings "
                               f"({' '.join(rec['eval_settings'])}); launch the grid again to "
                               f"re-evaluate")
      except FileNotFoundError:
        entry["reason"] = f"no {path}"
      except (OSError, ValueError, AttributeError) as e:
        entry["reason"] = f"cannot read {path} ({e})"
    runs.append(entry)
  group_axes = [a for a in manifest["axes"] if a != "seed"]
  return dict(name=manifest.get("name", os.path.basename(os.path.abspath(grid_dir))),
              axes=manifest["axes"], group_axes=group_axes, runs=runs,
              coupled=[list(g) for g in manifest.get("coupled") or []])


def _order(axes: dict, axis: str, value) -> tuple:
  """Sort key: the value's position in the manifest's axis list, unknown values last."""
  listed = [str(v) for v in axes.get(axis, [])]
  s = str(value)
  return (listed.index(s), "") if s in listed else (len(listed), s)


def group_rows(grid: dict) -> list[dict]:
  """One row per setting of the non-seed axes: the setting, n_seeds, missing, per-metric stats."""
  groups: dict[tuple, dict] = {}
  for run in grid["runs"]:
    key = tuple(str(run["overrides"].get(a)) for a in grid["group_axes"])
    g = groups.setdefault(key, dict(setting={a: run["overrides"].get(a)
                                             for a in grid["group_axes"]}, runs=[], missing=[]))
    (g["runs"] if run["summary"] is not None else g["missing"]).append(run)
  ordered = sorted(groups.values(), key=lambda g: [_order(grid["axes"], a, g["setting"][a])
                                                   for a in grid["group_axes"]])
  rows = []
  for g in ordered:
    row = dict(setting=g["setting"], n_seeds=len(g["runs"]),
               missing=[r["name"] for r in g["missing"]])
    for key, _, _ in METRICS:
      vals = [r["summary"][key] for r in g["runs"] if r["summary"].get(key) is not None]
      row[key] = mean_std(vals)
    rows.append(row)
  return rows


def marginal(grid: dict, axis: str, metric: str = "success_rate",
             where: dict | None = None) -> list[tuple]:
  """[(value, mean, std, n_seeds)] of `metric` vs `axis`, averaged over the other axes.

  For each value, each seed's runs (over all settings of the other axes) are averaged first; the
  point is the mean of those per-seed averages and the error bar their sample std (ddof=1). Runs
  without the seed axis all count as one seed. `where` ({axis: value}) keeps only matching runs.
  """
  per: dict[str, dict] = {}
  for run in grid["runs"]:
    if run["summary"] is None or run["summary"].get(metric) is None:
      continue
    if where and any(str(run["overrides"].get(a)) != str(v) for a, v in where.items()):
      continue
    v = run["overrides"].get(axis)
    cell = per.setdefault(str(v), dict(value=v, seeds={}))
    cell["seeds"].setdefault(str(run["overrides"].get("seed")), []).append(
        float(run["summary"][metric]))
  out = []
  for cell in sorted(per.values(), key=lambda c: _order(grid["axes"], axis, c["value"])):
    seed_means = [sum(v) / len(v) for v in cell["seeds"].values()]
    m, s = mean_std(seed_means)
    out.append((cell["value"], m, s, len(seed_means)))
  return out


def line_partners(grid: dict, axis: str) -> list[str]:
  """The axes coupled with `axis` whose values it does not determine (one plot line each).

  A coupled partner that is a function of `axis` (horizon = 16, 16, 20 for n_action = 4, 8, 16)
  adds nothing to a plot against `axis`. One that is not (beta_schedule = cosine, linear both at
  num_train_timesteps = 100) would be averaged into a single point, so it gets its own lines.
  """
  group = next((g for g in grid.get("coupled", []) if axis in g), [])
  partners = [a for a in group if a not in (axis, "seed")]
  seen: dict[str, set] = {}
  for value, *rest in zip(grid["axes"][axis], *(grid["axes"][a] for a in partners)):
    seen.setdefault(str(value), set()).add(tuple(str(r) for r in rest))
  return partners if any(len(v) > 1 for v in seen.values()) else []


def plot_series(grid: dict, axis: str, metric: str = "success_rate") -> list[tuple]:
  """[(label, xs, means, stds)] of `metric` vs `axis`: one line, or one per partner setting."""
  partners = line_partners(grid, axis)
  settings = [{}]
  if partners:
    settings = []
    for vals in zip(*(grid["axes"][a] for a in partners)):
      setting = dict(zip(partners, vals))
      if setting not in settings:
        settings.append(setting)
  out = []
  for setting in settings:
    pts = [p for p in marginal(grid, axis, metric, where=setting) if p[1] is not None]
    if pts:
      out.append((_setting_text(setting) if setting else "all", [p[0] for p in pts],
                  [p[1] for p in pts], [p[2] for p in pts]))
  return out


def _setting_text(setting: dict) -> str:
  return ", ".join(f"{a}={v}" for a, v in setting.items()) or "(single setting)"


def best_lines(rows: list[dict], label, n_key: str | None = None) -> list[str]:
  """'best <metric>' per metric over rows with a value: max or min as METRICS says."""
  lines = []
  for key, title, sign in METRICS:
    have = [r for r in rows if r[key][0] is not None]
    if not have:
      lines.append(f"- best {title}: — (no results)")
      continue
    best = have[0]
    for r in have[1:]:
      if sign * r[key][0] > sign * best[key][0]:
        best = r
    how = "highest" if sign > 0 else "lowest"
    seeds = f" ({best[n_key]} seeds)" if n_key else ""
    lines.append(f"- best {title} ({how}): {label(best)}: {_fmt(*best[key])}{seeds}")
  return lines


def write_grid_csv(path: str, grid: dict, rows: list[dict]) -> None:
  header = list(grid["group_axes"]) + ["n_seeds", "n_missing"]
  for key, _, _ in METRICS:
    header += [f"{key}_mean", f"{key}_std"]
  with open(path, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(header)
    for r in rows:
      line = [r["setting"][a] for a in grid["group_axes"]] + [r["n_seeds"], len(r["missing"])]
      for key, _, _ in METRICS:
        line += ["" if x is None else repr(float(x)) for x in r[key]]
      w.writerow(line)


def grid_markdown(grid: dict, rows: list[dict]) -> str:
  cols = list(grid["group_axes"]) + ["n seeds"] + [t for _, t, _ in METRICS]
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  for r in rows:
    cells = [str(r["setting"][a]) for a in grid["group_axes"]] + [str(r["n_seeds"])]
    cells += [_fmt(*r[key]) for key, _, _ in METRICS]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def report_grid(grid_dir: str, out: str) -> str:
  grid = load_grid(grid_dir)
  if grid["runs"] and all(r["summary"] is None for r in grid["runs"]):
    reasons = [f"{r['name']}: {r['reason']}" for r in grid["runs"][:3]]
    more = len(grid["runs"]) - len(reasons)
    raise ReportError(f"none of the {len(grid['runs'])} runs of {grid_dir} has results yet ("
                      + "; ".join(reasons) + (f"; {more} more" if more else "")
                      + "): launch it, or see python -m launch.grid status")
  rows = group_rows(grid)
  table = grid_markdown(grid, rows)
  cli.ensure_dir(out, "--out")
  write_grid_csv(os.path.join(out, "report.csv"), grid, rows)
  missing = [r for r in grid["runs"] if r["summary"] is None]
  axes = ", ".join(f"{a} = {v}" for a, v in grid["axes"].items())
  md = [f"# Grid {grid['name']}", "", f"Axes: {axes}. Mean ± sample std (ddof=1) over seeds.",
        "", table, "", "## Best setting", ""]
  md += best_lines(rows, lambda r: _setting_text(r["setting"]), "n_seeds")
  md += ["", f"## Missing runs ({len(missing)} of {len(grid['runs'])})", ""]
  md += [f"- {r['name']}: {r['reason']}" for r in missing] or ["none"]
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write("\n".join(md) + "\n")
  for axis, label in PLOT_AXES.items():
    if axis in grid["group_axes"] and len({str(v) for v in grid["axes"][axis]}) > 1:
      plot_lines(os.path.join(out, f"success_vs_{axis}.png"),
                 f"success vs {label}\n(mean over other axes; bars: std over seeds)", label,
                 "success rate", plot_series(grid, axis))
  return table


# ============================================================================ sweeps
SPACINGS = ("leading", "trailing", "linspace")  # dpjax.diffusion.TIMESTEP_SPACINGS (no jax here)


def _spacing(point: dict) -> str:
  """A sweep point's timestep spacing; points written before spacings were swept ran 'leading'."""
  return str(point.get("timestep_spacing", "leading"))


def shows_spacing(sweep: dict) -> bool:
  """Whether a sweep's report names timestep spacings: only where a point's is not 'leading' (or
  'uniform', a flow policy's only one), so a sweep of the reference spacing alone reads as it did
  before spacings were swept."""
  from dpjax.sweep import DEFAULT_SPACINGS
  return any(_spacing(p) not in DEFAULT_SPACINGS for p in sweep.get("points", []))


def _spacing_order(spacing: str) -> tuple:
  return (SPACINGS.index(spacing), "") if spacing in SPACINGS else (len(SPACINGS), spacing)


def sweep_rows(sweep: dict) -> list[dict]:
  rows = []
  spacing = shows_spacing(sweep)
  for p in sweep.get("points", []):
    s = p.get("summary", {})
    row = dict(setting={"sampler": p["sampler"], "num_inference_steps": p["num_inference_steps"],
                        "n_action": p["n_action"]})
    if spacing:
      row["setting"]["timestep_spacing"] = _spacing(p)
    for key, _, _ in METRICS:
      v = p.get("latency_ms") if key == "latency_ms" else s.get(key)
      row[key] = (None if v is None else float(v), None)
    row["mean_score"] = s.get("mean_score")
    rows.append(row)
  return sorted(rows, key=lambda r: (r["setting"]["sampler"],
                                     _spacing_order(r["setting"].get("timestep_spacing", "")),
                                     r["setting"]["n_action"],
                                     r["setting"]["num_inference_steps"]))


def report_sweep(sweep_dir: str, out: str) -> str:
  try:
    sweep = _read_json(os.path.join(sweep_dir, "sweep.json"))
  except (OSError, ValueError) as e:
    raise ReportError(f"cannot read {sweep_dir}/sweep.json ({e})")
  if not isinstance(sweep, dict) or not isinstance(sweep.get("points"), list):
    raise ReportError(f"{sweep_dir}/sweep.json has no 'points' list")
  for i, p in enumerate(sweep["points"]):
    missing = [k for k in ("sampler", "num_inference_steps", "n_action")
               if not isinstance(p, dict) or k not in p]
    if missing:
      raise ReportError(f"{sweep_dir}/sweep.json: point {i} has no {', '.join(missing)} (not "
                        f"written by dpjax.sweep?)")
  rows = sweep_rows(sweep)
  cli.ensure_dir(out, "--out")
  spacing = shows_spacing(sweep)
  axes = ["sampler", "num_inference_steps", "n_action"] + (["timestep_spacing"] if spacing else [])
  with open(os.path.join(out, "report.csv"), "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(axes + [k for k, _, _ in METRICS] + ["mean_score"])
    for r in rows:
      w.writerow([r["setting"][a] for a in axes]
                 + ["" if r[k][0] is None else repr(r[k][0]) for k, _, _ in METRICS]
                 + ["" if r["mean_score"] is None else repr(float(r["mean_score"]))])
  cols = (["sampler", "steps", "n_action"] + (["spacing"] if spacing else [])
          + [t for _, t, _ in METRICS])
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  for r in rows:
    lines.append("| " + " | ".join([str(r["setting"][a]) for a in axes]
                                   + [_fmt(r[k][0]) for k, _, _ in METRICS]) + " |")
  table = "\n".join(lines)
  T = sweep.get("num_train_timesteps")
  # a flow-matching checkpoint's sweep has no T: its time is continuous
  odes = sorted({str(r["setting"]["sampler"]) for r in rows})
  process = (f"num_train_timesteps {T}" if T is not None
             else f"flow matching ({' and '.join(odes)} ODE steps)")
  md = [f"# Sweep of {sweep.get('checkpoint')}", "",
        f"env {sweep.get('env')}, {sweep.get('episodes')} episodes per point, seed "
        f"{sweep.get('seed')} (same reset states for every point), {process}.", "", table, "",
        "## Best setting", ""]
  md += best_lines(rows, lambda r: _setting_text(r["setting"]))
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write("\n".join(md) + "\n")
  lines_by = {}
  for r in rows:
    lines_by.setdefault((r["setting"]["sampler"], r["setting"].get("timestep_spacing"),
                         r["setting"]["n_action"]), []).append(r)
  for key, ylabel, name in [("success_rate", "success rate", "success"),
                            ("latency_ms", "ms per action chunk (batch 1)", "latency")]:
    series = []
    for (sampler, sp, n), rs in lines_by.items():
      rs = [r for r in rs if r[key][0] is not None]
      label = f"{sampler}, n_action={n}" if sp is None else f"{sampler} {sp}, n_action={n}"
      series.append((label, [r["setting"]["num_inference_steps"] for r in rs],
                     [r[key][0] for r in rs], None))
    plot_lines(os.path.join(out, f"{name}_vs_num_inference_steps.png"),
               f"{name} vs inference steps", "inference steps", ylabel, series)
  return table


# ============================================================================ plots
def plot_lines(path: str, title: str, xlabel: str, ylabel: str, series) -> None:
  """One PNG of lines [(label, xs, ys, errs or None)]; numeric x on a log2 axis when it spans
  >= 8x (inference and diffusion steps), categorical x otherwise."""
  try:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
  except ImportError as e:
    raise ImportError("plots need matplotlib: install the optional extra 'dpjax[plots]' "
                      "(pip install 'dpjax[plots]')") from e
  fig = Figure(figsize=(5.5, 3.8), dpi=100)
  FigureCanvasAgg(fig)
  ax = fig.add_subplot(1, 1, 1)
  all_x = [x for _, xs, _, _ in series for x in xs]
  numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in all_x)
  if not numeric:
    try:
      all_x = [float(x) for x in all_x]
      numeric = True
    except (TypeError, ValueError):
      pass
  cats = list(dict.fromkeys(str(x) for _, xs, _, _ in series for x in xs))
  for label, xs, ys, errs in series:
    pos = [float(x) for x in xs] if numeric else [cats.index(str(x)) for x in xs]
    yerr = None if errs is None else [0.0 if e is None else e for e in errs]
    ax.errorbar(pos, ys, yerr=yerr, marker="o", capsize=3, label=label)
  if numeric and all_x:
    if min(all_x) > 0 and max(all_x) >= 8 * min(all_x):
      ax.set_xscale("log", base=2)
      ax.minorticks_off()
    ticks = sorted({float(x) for x in all_x})
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
  if not numeric:
    ax.set_xticks(range(len(cats)), cats)
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title, fontsize=9)
  ax.grid(alpha=0.3)
  if len(series) > 1:
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path)


# ============================================================================ entry point
def report(directory: str, out: str = "") -> str:
  """Write the report of a grid or sweep directory; returns its Markdown table."""
  directory = os.path.abspath(directory)
  out = os.path.abspath(out or os.path.join(directory, "report"))
  if os.path.isfile(os.path.join(directory, "manifest.json")):
    return report_grid(directory, out)
  if os.path.isfile(os.path.join(directory, "sweep.json")):
    return report_sweep(directory, out)
  raise ReportError(f"{directory} has neither manifest.json (a grid from launch/grid.py) nor "
                    f"sweep.json (a sweep from dpjax.sweep)")


def main(argv):
  if len(argv) != 2:
    raise app.UsageError("usage: python -m dpjax.report DIR [--out=DIR/report]")
  table = cli.exit_on_user_error(report, argv[1], FLAGS.out)
  print(table)
  print(f"wrote {os.path.abspath(FLAGS.out or os.path.join(argv[1], 'report'))}")


if __name__ == "__main__":
  define_flags()
  from dpjax import cli as _cli
  _cli.run(main)
