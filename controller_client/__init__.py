"""controller_client: receives states, runs FPBSMC + SMDO or a baseline, sends torque commands.

Run it with ``hil controller --help`` or ``controller-client``; see :mod:`controller_client.client`.
"""
