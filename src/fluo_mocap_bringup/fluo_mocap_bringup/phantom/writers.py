"""Writers of the lab's file formats: C3D (ezc3d), DICOM X-ray fluoroscopy (pydicom), session.yaml.

C3D as Vicon Nexus writes it: labels prefixed ``"<subject>:"``, POINT:UNITS mm, occluded samples
NaN with residual -1, SUBJECTS:NAMES / LABEL_PREFIXES, TRIAL:ACTUAL_START_FIELD, a non-zero first
frame, analog channels at an integer multiple of the point rate (volts, newtons).

DICOM: one file per frame (``fluoro/IM_00001.dcm``...) of X-Ray Radiofluoroscopic Image Storage,
MONOCHROME2 uint16 with 12 stored bits, DistanceSourceToDetector (the NOMINAL SID),
DistanceSourceToPatient, ImagerPixelSpacing (row, column), FrameTime / CineRate, AcquisitionDateTime
of each exposure on the fluoroscope's clock, InstanceNumber = acquisition index + 1 (gaps where frames
were dropped), a pseudonym for every patient tag and deterministic UIDs.
"""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

import numpy as np
import yaml

from fluo_common.constants import NS_PER_S, NS_PER_US

__all__ = ["write_c3d", "write_dicom_frame", "write_session_yaml"]


def write_c3d(path: Path, *, labels: list[str], prefix: str, points_mm: np.ndarray, visible: np.ndarray,
              rate_hz: float, first_frame: int, analog: np.ndarray, analog_labels: list[str],
              analog_units: list[str], analog_rate_hz: float, subject: str) -> Path:
    """Write a C3D file.

    Parameters
    ----------
    labels : list[str]
        Unprefixed labels; written as ``prefix + label`` (prefix may differ per label: pass a list).
    points_mm : ndarray (F, N, 3)
    visible : ndarray (F, N) bool
        False -> NaN coordinates and residual -1.
    first_frame : int
        ezc3d's 0-based first frame (the header stores it 1-based).
    analog : ndarray (C, S) with S = F * analog_rate / rate

    Notes
    -----
    Once SimpleITK is loaded (the volume reader's DICOM series path, nnU-Net), ezc3d's SWIG
    conversion of string parameters crashes the interpreter whatever the import order (both modules
    wrap ``std::vector<std::string>``). The file is then written by a fresh interpreter of the same
    environment, so the caller sees the same result.
    """
    kwargs = dict(labels=labels, prefix=prefix, points_mm=points_mm, visible=visible, rate_hz=rate_hz,
                  first_frame=first_frame, analog=analog, analog_labels=analog_labels,
                  analog_units=analog_units, analog_rate_hz=analog_rate_hz, subject=subject)
    if "SimpleITK" in sys.modules:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        proc = ctx.Process(target=_write_c3d, args=(Path(path),), kwargs=kwargs, name="c3d-writer")
        proc.start()
        proc.join()
        if proc.exitcode != 0:
            raise RuntimeError(f"{path}: the C3D writer process failed (exit code {proc.exitcode})")
        return Path(path)
    return _write_c3d(Path(path), **kwargs)


def _write_c3d(path: Path, *, labels: list[str], prefix: str, points_mm: np.ndarray, visible: np.ndarray,
               rate_hz: float, first_frame: int, analog: np.ndarray, analog_labels: list[str],
               analog_units: list[str], analog_rate_hz: float, subject: str) -> Path:
    import ezc3d

    F, N, _ = points_mm.shape
    ratio = analog_rate_hz / rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(f"analog rate {analog_rate_hz} must be an integer multiple of the point rate {rate_hz}")
    if analog.shape[1] != F * round(ratio):
        raise ValueError(f"analog has {analog.shape[1]} samples, expected {F * round(ratio)}")
    prefixes = prefix if isinstance(prefix, list) else [prefix] * N
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = [p + lab for p, lab in zip(prefixes, labels, strict=True)]
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [""] * N
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, N, F))
    p = np.transpose(points_mm, (2, 1, 0)).copy()
    vis = visible.T
    p[:, ~vis] = np.nan
    pts[:3] = p
    c["data"]["points"] = pts
    res = np.where(vis, 0.8, -1.0)[None, :, :]
    c["data"]["meta_points"]["residuals"] = res
    c["parameters"]["ANALOG"]["RATE"]["value"] = [float(analog_rate_hz)]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = list(analog_labels)
    c["parameters"]["ANALOG"]["DESCRIPTIONS"]["value"] = [""] * len(analog_labels)
    c["parameters"]["ANALOG"]["UNITS"]["value"] = list(analog_units)
    c["data"]["analogs"] = np.asarray(analog, float)[None, :, :]
    c.add_parameter("SUBJECTS", "NAMES", [subject])
    c.add_parameter("SUBJECTS", "LABEL_PREFIXES", [subject + ":"])
    c.add_parameter("SUBJECTS", "IS_STATIC", [0])
    c.add_parameter("TRIAL", "ACTUAL_START_FIELD", [int(first_frame) + 1, 0])
    c.add_parameter("TRIAL", "ACTUAL_END_FIELD", [int(first_frame) + F, 0])
    c.add_parameter("TRIAL", "CAMERA_RATE", [float(rate_hz)])
    c["header"]["points"]["first_frame"] = int(first_frame)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    c.write(str(path))
    return path


def _uid(*parts) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(prefix="1.2.826.0.1.3680043.8.498.", entropy_srcs=[str(p) for p in parts])


def _dt_str(ns: int) -> tuple[str, str, str]:
    t = _dt.datetime.fromtimestamp(ns // NS_PER_S, tz=_dt.UTC)
    us = (ns % NS_PER_S) // NS_PER_US
    date = t.strftime("%Y%m%d")
    tm = t.strftime("%H%M%S") + f".{us:06d}"
    return date + tm, date, tm


def write_dicom_frame(path: Path, pixels: np.ndarray, *, instance_number: int, acquisition_ns: int,
                      series_key: str, subject: str, sid_mm: float, pixel_spacing_mm: tuple[float, float],
                      source_to_patient_mm: float | None, frame_time_ms: float, view: str,
                      study_ns: int, series_description: str, exposure_ms: float = 8.0) -> Path:
    """Write one fluoroscopy frame as a DICOM file (explicit VR little endian, uncompressed)."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian

    sop_class = "1.2.840.10008.5.1.4.1.1.12.2"  # X-Ray Radiofluoroscopic Image Storage
    sop_uid = _uid(series_key, "sop", instance_number)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = "1.2.826.0.1.3680043.8.498.1"
    meta.ImplementationVersionName = "FLUO_PHANTOM"
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = sop_uid
    ds.StudyInstanceUID = _uid(series_key.split("/")[0], "study")
    ds.SeriesInstanceUID = _uid(series_key, "series")
    ds.FrameOfReferenceUID = _uid(series_key, "for")
    ds.Modality = "RF"
    ds.Manufacturer = "fluo-phantom"
    ds.ManufacturerModelName = "analytic phantom"
    ds.PatientName = subject
    ds.PatientID = subject
    ds.PatientBirthDate = ""
    ds.PatientSex = "O"
    ds.PatientIdentityRemoved = "YES"
    ds.DeidentificationMethod = "phantom: pseudonym only"
    _study_dt, study_date, study_tm = _dt_str(study_ns)
    acq_dt, acq_date, acq_tm = _dt_str(acquisition_ns)
    ds.StudyDate, ds.StudyTime = study_date, study_tm
    ds.SeriesDate, ds.SeriesTime = study_date, study_tm
    ds.AcquisitionDateTime = acq_dt
    ds.AcquisitionDate, ds.AcquisitionTime = acq_date, acq_tm
    ds.ContentDate, ds.ContentTime = acq_date, acq_tm
    ds.StudyID = "1"
    ds.SeriesNumber = 1
    ds.AcquisitionNumber = 1
    ds.InstanceNumber = int(instance_number)
    ds.SeriesDescription = series_description
    ds.ImageType = ["ORIGINAL", "PRIMARY", "SINGLE PLANE"]
    ds.PositionerPrimaryAngle = 90.0 if view == "lateral" else 0.0
    ds.PositionerSecondaryAngle = 0.0
    ds.DistanceSourceToDetector = f"{sid_mm:.1f}"
    if source_to_patient_mm is not None:
        ds.DistanceSourceToPatient = f"{source_to_patient_mm:.1f}"
        ds.EstimatedRadiographicMagnificationFactor = f"{sid_mm / source_to_patient_mm:.4f}"
    ds.ImagerPixelSpacing = [f"{pixel_spacing_mm[0]:.6g}", f"{pixel_spacing_mm[1]:.6g}"]
    ds.FrameTime = f"{frame_time_ms:.4f}"
    ds.CineRate = round(1000.0 / frame_time_ms)
    ds.RecommendedDisplayFrameRate = round(1000.0 / frame_time_ms)
    ds.KVP = "66"
    ds.XRayTubeCurrent = 40
    ds.ExposureTime = round(exposure_ms)  # ms (IS); 0: the ideal phantom's instant exposure
    ds.ExposureTimeInuS = float(exposure_ms) * 1000.0
    ds.RadiationSetting = "GR"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = int(pixels.shape[0]), int(pixels.shape[1])
    ds.BitsAllocated = 16
    ds.BitsStored = 12
    ds.HighBit = 11
    ds.PixelRepresentation = 0
    ds.PixelIntensityRelationship = "LOG"
    ds.PixelIntensityRelationshipSign = 1
    ds.WindowCenter = "2048"
    ds.WindowWidth = "4096"
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<u2").tobytes()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(str(path), enforce_file_format=True)
    return path


def write_session_yaml(path: Path, data: dict) -> Path:
    """Write ``session.yaml`` (keys in the documented order, see fluo_common.session)."""
    path = Path(path)
    path.write_text("# fluo phantom session (generated; ground truth in truth/, for evaluation only)\n"
                    + yaml.safe_dump(data, sort_keys=False))
    return path
