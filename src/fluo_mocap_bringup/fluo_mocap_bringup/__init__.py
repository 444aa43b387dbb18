"""Session readers (C3D, DICOM, volumes), phantom generator, replay, sync, MCAP recorder and player, graph runner, the fluo command."""

__version__ = "0.1.0"
