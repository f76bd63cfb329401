"""Closed-loop evaluation in the simulator: rollouts, success rates with Wilson intervals."""
