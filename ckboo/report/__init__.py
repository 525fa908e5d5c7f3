"""The reproduction report: report.md and run.json (:mod:`ckboo.report.report`), the figures
(:mod:`ckboo.report.figures`, :mod:`ckboo.report.plan_figures`) and the paper's published
values (:mod:`ckboo.report.paper`). Above the solvers: it reads their metadata."""
