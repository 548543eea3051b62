"""The operator's console: the `swab` command's modules (errors and exit codes, the operator's bus session,
progress display, the task runner's commands, the ledger)."""
