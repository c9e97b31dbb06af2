"""``python -m server.cli``: the ``sealab`` command."""

import sys

from server.cli import main

sys.exit(main())
