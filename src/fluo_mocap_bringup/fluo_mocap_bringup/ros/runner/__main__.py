"""``python -m fluo_mocap_bringup.ros.runner``: ``fluo run``."""

import sys

from fluo_mocap_bringup.ros.runner import main

sys.exit(main())
