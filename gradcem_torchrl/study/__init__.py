"""The learning-curve study of the paper's Section 4.4: grids of training runs.

``python -m pipelines.study --grid NAME`` (see :mod:`pipelines.study`). The modules:
:mod:`~gradcem_torchrl.study.grid` (grids and cells), :mod:`~gradcem_torchrl.study.cells`
(a cell's bookkeeping), :mod:`~gradcem_torchrl.study.runner` (cells in parallel),
:mod:`~gradcem_torchrl.study.curves` (result files), :mod:`~gradcem_torchrl.study.aggregate`
(statistics and the table), :mod:`~gradcem_torchrl.study.plots` (figures). Names below load
on first use; the aggregation needs the ``study`` extra (scipy, matplotlib).
"""

from __future__ import annotations

from gradcem_torchrl._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "GRIDS": "gradcem_torchrl.study.grid",
        "Cell": "gradcem_torchrl.study.grid",
        "StudyGrid": "gradcem_torchrl.study.grid",
        "TaskBudget": "gradcem_torchrl.study.grid",
        "CellPaths": "gradcem_torchrl.study.cells",
        "run_cell": "gradcem_torchrl.study.cells",
        "run_cells": "gradcem_torchrl.study.runner",
        "LegacyCurveWarning": "gradcem_torchrl.study.cells",
        "ResultFileError": "gradcem_torchrl.study.curves",
        "load_results": "gradcem_torchrl.study.aggregate",
        "study_table": "gradcem_torchrl.study.aggregate",
        "plot_study": "gradcem_torchrl.study.plots",
    },
)
