"""Task runner: the nucleic-acid sampling procedure as a state machine, supervised over Zenoh."""
