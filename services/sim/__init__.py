"""World simulator: the sampling station, the true robot shape and the tool-head physics (simulation only)."""
