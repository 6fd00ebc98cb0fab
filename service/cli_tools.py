"""Sub-commands of this group (being written)."""


def register(subparsers) -> None:
    """Add this group's sub-commands to the ``ranging`` parser."""
