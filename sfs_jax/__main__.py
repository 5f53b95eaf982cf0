"""``python -m sfs_jax ...`` and the ``sfs-jax`` console script: the command line
(:mod:`sfs_jax.apps.cli`), with SIGINT and SIGTERM answered at once (:mod:`sfs_jax.apps.signals`)."""

import sys

from .apps.signals import exit_on_signals

__all__ = ["entry"]


def entry() -> None:
    """Install the signal handlers first, then import and run the command line."""
    exit_on_signals()
    # lazy: the handlers answer a Ctrl-C during the imports too (pydantic, then JAX)
    from .apps.cli import main

    sys.exit(main())


if __name__ == "__main__":
    entry()
