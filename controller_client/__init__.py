"""controller_client: the process that runs FPBSMC + SMDO over UDP (issue 4; not built yet).

The control laws it will run live in :mod:`hil.controllers` and :mod:`hil.observer`.
"""
