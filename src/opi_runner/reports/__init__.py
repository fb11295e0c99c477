"""Reports: read finished runs from the MLflow store and write the paper's tables and figures.

Nothing here computes an experiment: the runs come from ``run.py -m`` with the grids in
``multirun_templates/`` (the ``make reproduce-*`` targets), and each module turns an MLflow
experiment into files: :mod:`.table1` (Table 1, md/csv/tex), :mod:`.fig5` (Figure 5, csv/png),
:mod:`.fig3` (Figure 3, csv/png).
"""
