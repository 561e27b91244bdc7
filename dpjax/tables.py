"""The Markdown result tables every CLI prints (eval, sweep, bench, launch.scaling)."""
from __future__ import annotations


def markdown(rows: list[dict], cols: list[tuple[str, str]] | None = None, fmt: str = ".3f",
             drop_empty: bool = False) -> str:
  """One row per dict. `cols` is [(key, header)] (default: every key, in first-seen order);
  floats are written with `fmt`; `drop_empty` leaves out the columns no row has."""
  if cols is None:
    keys = []
    for r in rows:
      keys += [k for k in r if k not in keys]
    cols = [(k, k) for k in keys]
  if drop_empty:
    cols = [c for c in cols if any(c[0] in r for r in rows)]
  lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "---|" * len(cols)]
  for r in rows:
    cells = [format(r[k], fmt) if isinstance(r.get(k), float) else str(r.get(k, ""))
             for k, _ in cols]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)
