"""The launcher of the multi-process bench (``hil run``): its options, the processes it starts and
supervises, and the summary and verdict of a run.
"""
