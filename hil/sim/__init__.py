"""The in-process closed loop: the scalar simulator, the vectorised batch, the command-link model and
the metrics every run is judged by.
"""
