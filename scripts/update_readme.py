"""Regenerate the README's results section from a compare.py output folder (never typed by hand).

    python scripts/update_readme.py results

Reads ``table1.csv`` and ``run.json`` (command, machine, wall time) in that folder and replaces
the text between ``<!-- results:begin -->`` and ``<!-- results:end -->``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from ckboo.atomic import write_text_atomic
from ckboo.paths import REPO_ROOT
from ckboo.report.report import budgets_text, fmt_number

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def table_markdown(df: pd.DataFrame) -> str:
    lines = []
    per_instance = df["instance"].nunique() <= 6
    groups = df.groupby("instance", sort=False) if per_instance else [("mean", df)]
    for name, sub in groups:
        title = name if per_instance else f"mean over {df['instance'].nunique()} instances"
        lines += [f"**{title}**", "",
                  "| Method | Obj. | Execution time (s) | Total arm distance (mm) | Time (min) "
                  "| vs clinical |", "|---|---:|---:|---:|---:|---:|"]
        clin = sub[sub["method"] == "clinical"]["treatment_time_min"].mean()
        for m in dict.fromkeys(sub["method"]):
            r = sub[sub["method"] == m][["objective", "exec_time_s", "arm_distance_mm",
                                         "treatment_time_min"]].mean()
            red = 100.0 * (r["treatment_time_min"] / clin - 1.0)
            lines.append(f"| {m} | {fmt_number(r['objective'], '.3f')} | "
                         f"{fmt_number(r['exec_time_s'], '.3f')} "
                         f"| {fmt_number(r['arm_distance_mm'], ',.0f')} | "
                         f"{fmt_number(r['treatment_time_min'], '.1f')} | "
                         f"{'' if m == 'clinical' else fmt_number(red, '+.0f') + ' %'} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("results", type=Path, help="a compare.py output folder")
    p.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md")
    a = p.parse_args()
    df = pd.read_csv(a.results / "table1.csv")
    info = json.loads((a.results / "run.json").read_text())
    lim = budgets_text(info.get("budgets", {}))
    body = (f"Produced by `{info['command']}` in {info['wall_s']['total']:.0f} s on "
            f"{info['cpu']['model']} ({info['cpu']['logical_cores']} cores), commit "
            f"`{(info['git']['commit'] or '?')[:12]}`; {lim}.\n\n{table_markdown(df)}")
    text = a.readme.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{a.readme}: markers {BEGIN} / {END} not found")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_text_atomic(a.readme, f"{head}{BEGIN}\n{body}\n{END}{tail}")
    print(f"updated {a.readme}")


if __name__ == "__main__":
    main()
