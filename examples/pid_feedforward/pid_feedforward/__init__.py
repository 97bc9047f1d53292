"""A control law that is not in the paper, for parafoil-hil: PID with computed-torque feed-forward."""

from pid_feedforward.law import PidFeedForward

__all__ = ["PidFeedForward"]
