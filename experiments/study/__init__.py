"""The study of ``docs/results.md``: ``config.py`` (its regimes and settings), ``summary.py``
(its summary template) and ``run.py`` (``python experiments/study/run.py REGIME``)."""
