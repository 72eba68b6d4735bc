"""The paper's example, reproduced: the table of Thm 1/2/3 and the figure (section 4).

- :mod:`~gym_nntrack.paper.reproduce`: :func:`~gym_nntrack.paper.reproduce.reproduce`
  (``nntrack reproduce``), the governor scenario and the table;
- :mod:`~gym_nntrack.paper.plotting`: the certified ellipses, the steady-state manifold and the
  time series (matplotlib, imported on use).
"""
