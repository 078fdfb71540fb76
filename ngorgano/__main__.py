"""``python -m ngorgano`` is the ``ngorgano`` command."""

import sys

from .cli import main

sys.exit(main())
