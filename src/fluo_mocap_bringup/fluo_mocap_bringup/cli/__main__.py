"""``python -m fluo_mocap_bringup.cli``: the ``fluo`` command."""

import sys

from fluo_mocap_bringup.cli import main

sys.exit(main())
