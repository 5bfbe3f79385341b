"""``python -m sim_harness.px4_standin``: one PX4 stand-in instance (sim_harness.px4_standin.standin.main)."""

import sys

from .standin import main

sys.exit(main())
