"""``python -m wamlab.cli``: the ``wamlab`` command."""

import sys

from wamlab.cli import main

sys.exit(main())
