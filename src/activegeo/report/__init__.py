"""The run report (``activegeo report RUN_DIR``): one offline HTML page plus PNG figures
built from a run folder's ``eval/<name>/metrics.json`` and ``episodes.jsonl``.

Modules: ``results`` (reading the evaluations), ``figures`` (summary plots), ``gallery``
(episode strips), ``html`` (``write_report``, the page).
"""

import matplotlib

# before any submodule imports pyplot: the report renders to files, never to a screen
matplotlib.use("Agg")
