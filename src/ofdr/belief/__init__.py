"""Beliefs: LQR steering gains, Kalman filter steps, the closed loop of true state and estimate,
and the belief propagators the planner asks for edge beliefs (:mod:`ofdr.belief.propagator`)."""
