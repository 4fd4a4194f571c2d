"""``python -m geoaac_gym.cli ...`` is ``geoaac-gym ...``."""

import sys

from geoaac_gym.cli import main

sys.exit(main())
