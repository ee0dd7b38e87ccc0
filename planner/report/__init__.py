"""The report stage: run journals, the plan and the fit -> figures (PNG), tables (Markdown,
JSON) and one self-contained HTML page (``planner report``), and the studies' tables and figures
(``planner study supports``, ``planner study control``; the studies' builds: planner/tools/). See
docs/report.md.

* ``runs.py``: one run's per-layer arrays of one part (journal + layer table), transitions;
* ``tables.py``: the metrics table in the paper's form, from ``run_metrics``;
* ``figures.py``: one matplotlib figure per topic (run, comparison, plan, fit, study);
* ``html.py``: the page, with every PNG embedded as a data URI;
* ``stage.py``: ``planner report``; ``study.py``: the studies' tables, figures and pages.
"""
