"""Regenerate the README's results section from a compare.py output (never typed by hand).

    python scripts/update_readme.py results/table1.csv

Replaces the text between ``<!-- results:begin -->`` and ``<!-- results:end -->``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pandas as pd

from ckboo.atomic import write_text_atomic
from ckboo.paths import REPO_ROOT

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _num(v: float, fmt: str) -> str:
    return "NA" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def table_markdown(df: pd.DataFrame) -> str:
    lines = []
    per_instance = df["instance"].nunique() <= 6
    groups = df.groupby("instance", sort=False) if per_instance else [("mean", df)]
    for name, sub in groups:
        title = name if per_instance else f"mean over {df['instance'].nunique()} instances"
        lines += [f"**{title}**", "",
                  "| Method | Obj. | Execution time (s) | Total arm distance (mm) | Time (min) |",
                  "|---|---:|---:|---:|---:|"]
        for m in dict.fromkeys(sub["method"]):
            r = sub[sub["method"] == m][["objective", "exec_time_s", "arm_distance_mm",
                                         "treatment_time_min"]].mean()
            lines.append(f"| {m} | {_num(r['objective'], '.3f')} | {_num(r['exec_time_s'], '.3f')} "
                         f"| {_num(r['arm_distance_mm'], ',.0f')} | "
                         f"{_num(r['treatment_time_min'], '.1f')} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("csv", type=Path)
    p.add_argument("--command", default="", help="the command that produced the CSV")
    p.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md")
    a = p.parse_args()
    df = pd.read_csv(a.csv)
    body = table_markdown(df)
    if a.command:
        body = f"Produced by `{a.command}`:\n\n{body}"
    text = a.readme.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{a.readme}: markers {BEGIN} / {END} not found")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_text_atomic(a.readme, f"{head}{BEGIN}\n{body}\n{END}{tail}")
    print(f"updated {a.readme}")


if __name__ == "__main__":
    main()
