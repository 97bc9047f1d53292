"""Studies over many runs: the paper's experiments and claims, campaigns on Dask, the latency study and
the model check.
"""
