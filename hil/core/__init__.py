"""The pure math of the bench: plants, control laws, the SMDO, the prescribed-performance funnel,
faults, references, disturbances, the servo model and the netem impairment model.

Every block is a step function with explicit state and parameters: no sockets, no clocks, no files.
Nothing here imports another layer of ``hil``.
"""
