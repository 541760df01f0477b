"""Command line: `python -m sweeps {paper,demo} ...`. Bad input exits with status 2 and one line.

The project's XLA CPU settings (`gcjax.xla_flags`) are applied before JAX starts."""

import sys

from gcjax import xla_flags

xla_flags.apply()

from sweeps.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
