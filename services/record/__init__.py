"""Recording of the bus to MCAP, a recovering reader, and deterministic replay (`swab record`, `swab replay`)."""
