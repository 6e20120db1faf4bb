"""``python -m jaxctcr.cli``: the ``jaxctcr`` program."""

import sys

from . import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
