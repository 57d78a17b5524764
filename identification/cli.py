"""Command-line entry points of the identification package (filled in by issue 3)."""


def register(subparsers) -> None:
    """Add this package's subcommands to the ``hasta`` parser."""
