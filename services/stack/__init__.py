"""`swab up`: the whole service stack on one machine, on an embedded Zenoh router."""
