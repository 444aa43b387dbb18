"""Session readers (pure cores): C3D, exposure pulses, DICOM fluoroscopy, bone volumes."""
