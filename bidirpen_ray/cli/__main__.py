"""``python -m bidirpen_ray.cli``: the ``bidirpen`` command."""

import sys

from bidirpen_ray.cli import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
