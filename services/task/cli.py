"""The operator's commands moved to the `swab` console (services/console/, on typer); this keeps
`services.task.cli.main(["run", ...])` working for older callers and scripts."""

from __future__ import annotations


def main(argv: list[str]) -> int:
    """`swab ARGV...` in this process; returns the exit code."""
    from services.cli import run

    return run(argv)


def __getattr__(name: str) -> object:
    # publish_estop, follow: where they live now (imported lazily: the console imports this package's modules).
    if name == "publish_estop":
        from services.console.safety import publish_estop

        return publish_estop
    if name == "follow":
        from services.console.follow import follow

        return follow
    raise AttributeError(name)
