"""`trust-monitor bench`: the paper's experiments reproduced with simulated operators."""
