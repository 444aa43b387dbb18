"""Session readers (pure cores): C3D, exposure pulses, DICOM fluoroscopy, bone volumes.

* :func:`read_c3d` -> :class:`C3DTrial` (markers in mm, NaN + mask where occluded, analog channels)
* :func:`detect_pulses`, :func:`pulse_times_from_c3d`, :func:`read_pulse_csv` -> exposure times, int64 ns on
  the MoCap clock; :func:`session_pulse_times` picks a session's source (analog channel or pulse CSV)
* :func:`read_fluoro` -> :class:`FluoroSeries` (lazy frames, timing, geometry; no patient tags)
* :func:`read_volume` -> :class:`Volume` (RAS voxel order, spacing, bone frame at the volume centre)

The third-party readers (ezc3d, pydicom, nibabel, SimpleITK) are imported on first use.
"""

from .c3d import C3DTrial, ChannelNotFoundError, read_c3d
from .dicom import FluoroSeries, read_fluoro
from .pulses import detect_pulses, pulse_levels, pulse_times_from_c3d, read_pulse_csv, session_pulse_times
from .volume import Volume, read_volume

__all__ = [
    "C3DTrial",
    "ChannelNotFoundError",
    "FluoroSeries",
    "Volume",
    "detect_pulses",
    "pulse_levels",
    "pulse_times_from_c3d",
    "read_c3d",
    "read_fluoro",
    "read_pulse_csv",
    "read_volume",
    "session_pulse_times",
]
