"""Session readers (C3D, DICOM, volumes), the phantom generator, replay, sync, MCAP recorder and
player, the launch-free graph runner and the ``fluo`` command."""

__version__ = "0.1.0"
