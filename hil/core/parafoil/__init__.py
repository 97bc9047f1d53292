"""The parafoil-substage combination: parameter sets, apparent mass and the 9-DOF model."""
