"""The paper's result tables: tracking error (Table 2), success rate (Table 3), max level.

Every table comes as (markdown, csv). The markdown has one row per method and marks the best
value of each column bold (all of them on a tie, compared at the shown precision); the CSV is
long format, one row per method and column, with plain numbers and a 1/0 ``best`` flag.
A cell a method has no records for reads "–" in the markdown and has no CSV row.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

from common.tasks import TRAIN_TASKS
from evaluation.protocol import (
    LEVEL_BUCKETS,
    PROTOCOL_TERRAINS,
    EpisodeRecord,
    eta_summary,
    success_summary,
)

MISSING = "–"
OVERALL = "Overall"


def _best_flags(values: Sequence[float | None], digits: int, higher_is_better: bool) -> list[bool]:
    """Which of the values are best (rounded to ``digits``, so shown ties all count)."""
    shown = [None if v is None else round(v, digits) for v in values]
    present = [v for v in shown if v is not None]
    if not present:
        return [False] * len(values)
    best = max(present) if higher_is_better else min(present)
    return [v is not None and v == best for v in shown]


def _md_cell(text: str, bold: bool) -> str:
    return f"**{text}**" if bold else text


def _md_escape(text: str) -> str:
    return text.replace("|", r"\|")


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(_md_escape(h) for h in header) + " |"]
    lines.append("|" + "|".join([" --- "] + [" :---: "] * (len(header) - 1)) + "|")
    for row in rows:
        lines.append("| " + " | ".join([_md_escape(row[0]), *row[1:]]) + " |")
    return "\n".join(lines) + "\n"


def _csv(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def _terrains_present(results: dict[str, list[EpisodeRecord]]) -> list[str]:
    """Protocol labels that occur in any method's records, in PROTOCOL_TERRAINS order."""
    seen = {r.terrain for records in results.values() for r in records}
    return [t for t in PROTOCOL_TERRAINS if t in seen]


def eta_table(results: dict[str, list[EpisodeRecord]]) -> tuple[str, str]:
    """Table 2: tracking error eta per method, level bucket and terrain (lower is better).

    results: method name -> its episode records. Columns: each bucket of LEVEL_BUCKETS, and
    within it each terrain (PROTOCOL_TERRAINS order) any method has records for there; cells
    "mean ± std" of eta (dimensionless mix of m/s and rad/s errors), 3 decimals.
    Returns (markdown, csv with ``method,bucket,terrain,eta_mean,eta_std,episodes,best``).
    """
    summaries = {m: eta_summary(records) for m, records in results.items()}
    present = {key for s in summaries.values() for key in s}
    columns = [
        (bucket, terrain)
        for bucket in LEVEL_BUCKETS
        for terrain in PROTOCOL_TERRAINS
        if (terrain, bucket) in present
    ]
    methods = list(results)
    best: dict[tuple[str, str], list[bool]] = {}
    for bucket, terrain in columns:
        means = [
            summaries[m][(terrain, bucket)][0] if (terrain, bucket) in summaries[m] else None
            for m in methods
        ]
        best[(bucket, terrain)] = _best_flags(means, 3, higher_is_better=False)

    md_rows: list[list[str]] = []
    csv_rows: list[list[object]] = []
    for i, method in enumerate(methods):
        row = [method]
        for bucket, terrain in columns:
            stats = summaries[method].get((terrain, bucket))
            if stats is None:
                row.append(MISSING)
                continue
            mean, std, n = stats
            is_best = best[(bucket, terrain)][i]
            row.append(_md_cell(f"{mean:.3f} ± {std:.3f}", is_best))
            csv_rows.append([method, bucket, terrain, f"{mean:.6f}", f"{std:.6f}", n, int(is_best)])
        md_rows.append(row)
    header = ["Method"] + [f"{bucket} {terrain}" for bucket, terrain in columns]
    csv_header = ["method", "bucket", "terrain", "eta_mean", "eta_std", "episodes", "best"]
    return _markdown(header, md_rows), _csv(csv_header, csv_rows)


def _success_columns(records: list[EpisodeRecord]) -> dict[str, tuple[float, int]]:
    """terrain (and "Overall") -> (success rate in %, episodes) over the records."""
    columns = success_summary(records)
    if records:
        columns[OVERALL] = (100.0 * sum(r.success for r in records) / len(records), len(records))
    return columns


def success_table(results: dict[str, list[EpisodeRecord]]) -> tuple[str, str]:
    """Table 3: success rate in % per method and terrain, plus "Overall" (higher is better).

    results: method name -> its episode records. Columns: each terrain (PROTOCOL_TERRAINS
    order) any method has records for, then "Overall", the rate over all of that method's
    episodes; cells with 1 decimal. Returns (markdown, csv with
    ``method,terrain,success_rate,episodes,best``; the overall row has terrain "Overall").
    """
    terrains = _terrains_present(results)
    methods = list(results)
    columns = [*terrains, OVERALL]
    per_method = {m: _success_columns(results[m]) for m in methods}
    stats = {c: [per_method[m].get(c) for m in methods] for c in columns}
    best = {
        c: _best_flags([None if s is None else s[0] for s in stats[c]], 1, higher_is_better=True)
        for c in columns
    }
    md_rows: list[list[str]] = []
    csv_rows: list[list[object]] = []
    for i, method in enumerate(methods):
        row = [method]
        for column in columns:
            s = stats[column][i]
            if s is None:
                row.append(MISSING)
                continue
            rate, n = s
            row.append(_md_cell(f"{rate:.1f}", best[column][i]))
            csv_rows.append([method, column, f"{rate:.6f}", n, int(best[column][i])])
        md_rows.append(row)
    csv_header = ["method", "terrain", "success_rate", "episodes", "best"]
    return _markdown(["Method", *columns], md_rows), _csv(csv_header, csv_rows)


def _terrain_order(name: str) -> tuple[int, str]:
    if name in TRAIN_TASKS:
        return TRAIN_TASKS.index(name), ""
    return len(TRAIN_TASKS), name


def max_level_table(levels: dict[str, dict[str, int]]) -> tuple[str, str]:
    """The highest curriculum level (0-5) each method's slots hold on each training terrain.

    levels: method -> env terrain name -> max level. Columns: the union of terrains, in
    TRAIN_TASKS order (others after, by name); higher is better.
    Returns (markdown, csv with ``method,terrain,max_level,best``).
    """
    methods = list(levels)
    terrains = sorted({t for per in levels.values() for t in per}, key=_terrain_order)
    best = {
        t: _best_flags(
            [None if t not in levels[m] else float(levels[m][t]) for m in methods],
            0,
            higher_is_better=True,
        )
        for t in terrains
    }
    md_rows: list[list[str]] = []
    csv_rows: list[list[object]] = []
    for i, method in enumerate(methods):
        row = [method]
        for terrain in terrains:
            if terrain not in levels[method]:
                row.append(MISSING)
                continue
            level = int(levels[method][terrain])
            row.append(_md_cell(str(level), best[terrain][i]))
            csv_rows.append([method, terrain, level, int(best[terrain][i])])
        md_rows.append(row)
    csv_header = ["method", "terrain", "max_level", "best"]
    return _markdown(["Method", *terrains], md_rows), _csv(csv_header, csv_rows)


def write_tables(
    out_dir: Path,
    results: dict[str, list[EpisodeRecord]],
    max_levels: dict[str, dict[str, int]] | None = None,
) -> list[Path]:
    """Write table2_tracking_error, table3_success_rate and (with max_levels) table_max_level,
    each as .md and .csv, into out_dir (created if needed). Returns the written paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tables = [("table2_tracking_error", eta_table(results))]
    tables.append(("table3_success_rate", success_table(results)))
    if max_levels is not None:
        tables.append(("table_max_level", max_level_table(max_levels)))
    paths: list[Path] = []
    for stem, (markdown, csv_text) in tables:
        for suffix, text in ((".md", markdown), (".csv", csv_text)):
            path = out_dir / f"{stem}{suffix}"
            path.write_text(text, encoding="utf-8")
            paths.append(path)
    return paths
