"""The files of a single-radiograph registration (``fluo register``): the image, the bone model, the
camera and the pose JSON, read into the arrays and transforms the core takes.

Every reader raises :class:`InputError` (a ``ValueError``) whose message names the file and, where it
applies, the field; the CLI turns it into exit status 2.

Image intensity
---------------
The core expects bone *darker* than soft tissue (:meth:`fluo_register.optimise.Registrar.register`), as
an X-ray image displayed the usual way (high values bright, MONOCHROME2) shows it: bone attenuates, so
fewer photons reach the detector behind it. Our fluoroscopy (MONOCHROME2 DICOM) and the Autoscoper
radiographs (uint8 TIFF, PhotometricInterpretation BlackIsZero, background 255, bone darker) are stored
that way. Files that declare the opposite storage, DICOM ``MONOCHROME1`` and TIFF ``WhiteIsZero``, are
inverted on reading (``max - value``: the automatic rule); ``invert=True`` inverts once more, for a file
that stores bone brighter without saying so (an exported DRR, a negative).

Pose JSON
---------
A start pose is a JSON object with a 4x4 homogeneous matrix (row-major nested lists, translation in mm)
under one of::

    "T_cam_from_bone"    bone pose in the thesis camera frame ``cam`` of *this* camera file
    "T_world_from_bone"  bone pose in the camera file's lab frame (the MoCap frame of a fluo calibration
                         file, the XMALab lab frame of a MayaCam file); camera independent

When both are present, ``T_world_from_bone`` is used (the pose may come from a run in another camera of
the same lab). An optional ``"units"`` must be ``"mm"``. The output of ``fluo register``
(:func:`pose_to_json`) is itself a valid start pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.errors import FieldError
from fluo_common.io.volume import Volume, read_volume
from fluo_common.transforms import Pose6, RigidTransform
from fluo_register.render import RenderModel

__all__ = [
    "POSE_FORMAT",
    "CameraModel",
    "InputError",
    "Radiograph",
    "StartPose",
    "pose_to_json",
    "read_bone_model",
    "read_camera",
    "read_mask",
    "read_radiograph",
    "read_start_pose",
    "write_json",
]

#: ``format`` of the pose JSON that ``fluo register`` writes.
POSE_FORMAT = "fluo-register-pose/1"

_MESH_SUFFIXES = (".stl", ".ply", ".obj")
_TIFF_SUFFIXES = (".tif", ".tiff")
#: Largest gap between ``T_world_from_bone`` and ``T_cam_from_bone`` of one file that counts as agreement.
_AGREE_MM, _AGREE_DEG = 1e-3, 1e-4


class InputError(FieldError):
    """A registration input is missing or malformed; the message names the file and the field."""


# ----------------------------------------------------------------------------------------------- image
@dataclass(frozen=True)
class Radiograph:
    """One X-ray image ready for registration.

    Attributes
    ----------
    path : Path
    pixels : ndarray, shape (H, W), float64
        Intensities with bone darker than soft tissue (module notes), in the file's units.
    frame : int
        Position of the frame in a DICOM series (0 for a still image).
    inverted : bool
        Whether the stored values were inverted (automatic rule, ``invert``, or both cancelling).
    storage : str
        What the file declares: ``MONOCHROME2`` / ``MONOCHROME1`` (DICOM), ``BlackIsZero`` /
        ``WhiteIsZero`` (TIFF), ``grey`` (PNG/JPEG).
    """

    path: Path
    pixels: np.ndarray
    frame: int
    inverted: bool
    storage: str

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.pixels.shape[0]), int(self.pixels.shape[1])


def _full_scale(a: np.ndarray) -> float:
    if np.issubdtype(a.dtype, np.integer):
        return float(np.iinfo(a.dtype).max) if a.dtype.itemsize == 1 else float(max(int(a.max()), 1))
    return float(np.nanmax(a))


def read_radiograph(path: str | Path, *, frame: int = 0, invert: bool = False) -> Radiograph:
    """Read one radiograph: a DICOM file (``.dcm``, ``.dicom`` or no suffix) or folder (frame ``frame``),
    a TIFF, a PNG or a JPEG.

    Parameters
    ----------
    path : str or Path
    frame : int
        Frame position in a DICOM series (:meth:`fluo_common.io.dicom.FluoroSeries.frame`); must be 0
        for other files.
    invert : bool
        Invert once more after the automatic rule (module notes, "Image intensity").

    Returns
    -------
    Radiograph

    Raises
    ------
    InputError
        Missing or unreadable file, not a single 2-D greyscale image, frame out of range.

    Notes
    -----
    Inversion is ``max - value`` with ``max`` the full scale of an 8-bit image (255), else the image's
    own maximum (16-bit data rarely fill their range); intensities are not otherwise rescaled.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, None, "no such image file")
    low = path.name.lower()
    if low.endswith((".dcm", ".dicom")) or path.is_dir() or not path.suffix:  # DICOM files often lack one
        from fluo_common.io.dicom import read_fluoro

        try:
            series = read_fluoro(path)
            if not 0 <= frame < series.n_frames:
                raise InputError(path, "frame", f"{frame} is out of range (the series has {series.n_frames} "
                                                f"frame(s), 0..{series.n_frames - 1})")
            a = np.asarray(series.frame(frame))
        except InputError:
            raise
        except ValueError as exc:
            raise InputError(path, None, str(exc).removeprefix(f"{path}: ")) from None
        storage = str(series.photometric_interpretation)
        auto = storage == "MONOCHROME1"
    else:
        if frame != 0:
            raise InputError(path, "frame", f"{frame} given for a still image (only DICOM series have frames)")
        if low.endswith(_TIFF_SUFFIXES):
            import tifffile

            try:
                with tifffile.TiffFile(path) as tif:
                    if len(tif.pages) != 1:
                        raise InputError(path, None, f"a TIFF of {len(tif.pages)} pages; a radiograph is one page")
                    page = tif.pages[0]
                    a = np.asarray(page.asarray())
                    photometric = int(page.photometric)
            except InputError:
                raise
            except Exception as exc:  # tifffile raises several types on corrupt files
                raise InputError(path, None, f"unreadable TIFF ({exc.__class__.__name__}: {exc})") from None
            storage = {0: "WhiteIsZero", 1: "BlackIsZero"}.get(photometric, f"photometric {photometric}")
            auto = photometric == 0
        elif low.endswith((".png", ".jpg", ".jpeg")):
            from PIL import Image

            try:
                with Image.open(path) as im:
                    a = np.asarray(im.convert("L") if im.mode in ("RGB", "RGBA", "P", "LA") else im)
            except OSError as exc:
                raise InputError(path, None, f"unreadable image ({exc})") from None
            storage, auto = "grey", False
        else:
            raise InputError(path, None, "unsupported image type (DICOM .dcm or folder, TIFF, PNG or JPEG)")
    if a.ndim != 2:
        raise InputError(path, None, f"an image of shape {a.shape}; a radiograph must be a 2-D greyscale image")
    flip = auto != bool(invert)
    px = a.astype(np.float64)
    if flip:
        px = _full_scale(a) - px
    return Radiograph(path, px, int(frame), flip, storage)


def read_mask(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A bone segmentation (PNG/TIFF, non-zero = bone) -> bool (H, W); its size must be ``shape``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "no such mask file")
    try:
        if path.name.lower().endswith(_TIFF_SUFFIXES):
            import tifffile

            a = np.asarray(tifffile.imread(path))
        else:
            from PIL import Image

            with Image.open(path) as im:
                a = np.asarray(im)
    except Exception as exc:  # PIL / tifffile raise several types on corrupt files
        raise InputError(path, None, f"unreadable mask ({exc.__class__.__name__}: {exc})") from None
    if a.ndim == 3:
        a = a[..., :3].max(axis=-1)
    if a.shape != tuple(shape):
        raise InputError(path, None, f"mask of {a.shape[1]}x{a.shape[0]} px (width x height); the image is "
                                     f"{shape[1]}x{shape[0]}")
    return a != 0


# ---------------------------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class CameraModel:
    """A calibrated X-ray camera.

    Attributes
    ----------
    path : Path
    kind : {"fluo-calibration", "mayacam"}
    intrinsics : Intrinsics
    T_cam_from_world : RigidTransform or None
        Thesis camera frame from the file's lab frame (``world_frame``); None when the file has none.
    world_frame : str
        ``mocap`` for a fluo calibration file, ``world`` (the XMALab lab frame) for a MayaCam file.
    pixel_spacing_mm : (float, float) or None
        Detector pixel spacing (row, column) when the file records it (a fluo calibration file does, a
        MayaCam file does not).
    """

    path: Path
    kind: str
    intrinsics: Intrinsics
    T_cam_from_world: RigidTransform | None
    world_frame: str
    pixel_spacing_mm: tuple[float, float] | None = None

    @property
    def has_world(self) -> bool:
        return self.T_cam_from_world is not None


def read_camera(path: str | Path) -> CameraModel:
    """Read a camera: our calibration file (``fluo calibrate``, YAML ``format: fluo-calibration/1``) or an
    Autoscoper / XMALab MayaCam 2.0 text file (first line ``image size``).

    Raises
    ------
    InputError
        Missing file, neither format, or a malformed field (named).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "no such camera file (a fluo calibration .yaml or a MayaCam .txt)")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(path, None, "not a text file (a fluo calibration .yaml or a MayaCam .txt)") from None
    first = next((ln.strip().lower() for ln in text.splitlines() if ln.strip()), "")
    if first == "image size":
        from fluo_calib.autoscoper import parse_mayacam

        try:
            cam = parse_mayacam(text, path=str(path), world_frame="world")
        except ValueError as exc:
            raise InputError(path, None, str(exc).removeprefix(f"{path}: ")) from None
        return CameraModel(path, "mayacam", cam.intrinsics, cam.T_cam_from_world, "world")
    from fluo_calib.calibration_file import FORMAT, load_calibration

    if FORMAT not in text:
        raise InputError(path, None, f"neither a fluo calibration file (format: {FORMAT}) nor a MayaCam file "
                                     f"(first line 'image size'); first line is {first[:60]!r}")
    try:
        cal = load_calibration(path)
    except ValueError as exc:  # CalibrationFileError names the file and the field already
        raise InputError(path, None, str(exc).removeprefix(f"{path}: ")) from None
    return CameraModel(path, "fluo-calibration", cal.intrinsics, cal.T_cam_from_mocap, "mocap",
                       tuple(float(v) for v in cal.pixel_spacing_mm))


# ------------------------------------------------------------------------------------------ bone model
def read_bone_model(path: str | Path, *, kind: str | None = None, threshold: float | None = None,
                    voxel_size_mm: tuple[float, float, float] | None = None) -> tuple[RenderModel, Volume]:
    """Read a bone model and build its :class:`~fluo_register.render.RenderModel`.

    Parameters
    ----------
    path : str or Path
        NIfTI, DICOM series folder, multi-page TIFF stack (with ``voxel_size_mm``) or a closed mesh
        (:func:`fluo_common.io.volume.read_volume`).
    kind : {"fraction", "ct"}, optional
        How voxel values become attenuation (:meth:`RenderModel.from_volume`). Default: ``fraction`` when
        every value lies in [0, 1] (a mask, a partial-volume fraction, a mesh); any other volume must say
        which it is, so that a CT is never silently read as a solid block.
    threshold : float, optional
        ``fraction``: values above it are bone; ``ct``: the value subtracted before scaling (file units).
    voxel_size_mm : (sx, sy, sz), optional
        For a TIFF stack (required there): mm along columns, rows and between pages.

    Returns
    -------
    (RenderModel, Volume)

    Raises
    ------
    InputError
        Unreadable model, a volume whose values need ``kind``, ``ct`` for a mesh, no bone voxel.
    """
    path = Path(path)
    if kind not in (None, "fraction", "ct"):
        raise InputError(path, "bone kind", f"must be 'fraction' or 'ct', got {kind!r}")
    is_mesh = path.name.lower().endswith(_MESH_SUFFIXES)
    if is_mesh and kind == "ct":
        raise InputError(path, "bone kind", "a mesh is a solid surface: use 'fraction' (the default)")
    try:
        volume = read_volume(path, voxel_size_mm=None if voxel_size_mm is None else tuple(voxel_size_mm))
    except FileNotFoundError:
        raise InputError(path, None, "no such bone model file or DICOM folder") from None
    except ValueError as exc:
        raise InputError(path, None, str(exc).removeprefix(f"{path}: ")) from None
    if kind is None:
        lo, hi = float(np.min(volume.data)), float(np.max(volume.data))
        if lo < 0.0 or hi > 1.0:
            raise InputError(path, "bone kind", f"values from {lo:g} to {hi:g}: say what they are: "
                                                f"--bone-kind ct --threshold X for a CT (X: the value below "
                                                f"which a voxel is not bone), or --bone-kind fraction "
                                                f"--threshold X for a label mask")
        kind = "fraction"
    try:
        model = RenderModel.from_volume(volume, kind=kind, threshold=threshold)
    except ValueError as exc:
        raise InputError(path, None, str(exc).removeprefix(f"{volume.path}: ")) from None
    return model, volume


# ------------------------------------------------------------------------------------------ pose JSON
@dataclass(frozen=True)
class StartPose:
    """A start pose read from JSON.

    Attributes
    ----------
    T_cam_from_bone : RigidTransform
        In the camera it was read for.
    source_field : str
        ``T_cam_from_bone`` or ``T_world_from_bone``: which field of the file was used.
    path : Path
    """

    T_cam_from_bone: RigidTransform
    source_field: str
    path: Path


def _matrix_field(raw: dict, key: str, path: Path, to_frame: str, from_frame: str) -> RigidTransform:
    v = raw[key]
    try:
        M = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, key, "must be a 4x4 matrix of numbers (nested lists, rows first)") from None
    if M.shape != (4, 4):
        raise InputError(path, key, f"must be a 4x4 matrix (nested lists, rows first), got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise InputError(path, key, "contains a non-finite number")
    try:
        return RigidTransform.from_matrix(M, to_frame=to_frame, from_frame=from_frame)
    except ValueError as exc:
        raise InputError(path, key, f"is not a rigid transform ({exc})") from None


def read_start_pose(path: str | Path, camera: CameraModel) -> StartPose:
    """Read a pose JSON (module notes, "Pose JSON") and express it in ``camera``'s frame.

    Raises
    ------
    InputError
        Missing file, invalid JSON, no pose field, a field that is not a rigid 4x4 matrix, units other
        than mm, ``T_world_from_bone`` for a camera without a lab frame.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "no such pose file")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"is not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise InputError(path, None, "must be a JSON object with 'T_cam_from_bone' or 'T_world_from_bone'")
    units = raw.get("units", "mm")
    if units != "mm":
        raise InputError(path, "units", f"must be 'mm' (translations in millimetres), got {units!r}")
    has_cam, has_world = "T_cam_from_bone" in raw, "T_world_from_bone" in raw
    if not (has_cam or has_world):
        raise InputError(path, "T_cam_from_bone",
                         "is missing (give a 4x4 'T_cam_from_bone', or 'T_world_from_bone' in the camera "
                         "file's lab frame)")
    T_cam = _matrix_field(raw, "T_cam_from_bone", path, "cam", "bone") if has_cam else None
    if has_world:
        T_world = _matrix_field(raw, "T_world_from_bone", path, "world", "bone")
        if camera.T_cam_from_world is None:
            if T_cam is not None:
                return StartPose(T_cam, "T_cam_from_bone", path)
            raise InputError(path, "T_world_from_bone", f"the camera {camera.path} defines no lab frame; give "
                                                        f"'T_cam_from_bone'")
        T_cw = camera.T_cam_from_world.relabel(from_frame="world")
        return StartPose(T_cw @ T_world, "T_world_from_bone", path)
    return StartPose(_matrix_field(raw, "T_cam_from_bone", path, "cam", "bone"), "T_cam_from_bone", path)


def _plain(x: Any) -> Any:
    """numpy scalars and arrays, tuples, paths -> JSON types; NaN/inf -> None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, Path):
        return str(x)
    return x


def pose_to_json(T_cam_from_bone: RigidTransform, camera: CameraModel, **extra: Any) -> dict[str, Any]:
    """The pose JSON of ``T_cam_from_bone`` (module notes): ``T_cam_from_bone``, ``T_world_from_bone``
    when the camera has a lab frame, the informative 6-DoF pose, then ``extra`` (made JSON-plain)."""
    out: dict[str, Any] = {"format": POSE_FORMAT, "units": "mm", "camera": str(camera.path),
                           "T_cam_from_bone": T_cam_from_bone.as_matrix().tolist()}
    if camera.T_cam_from_world is not None:
        T_world = camera.T_cam_from_world.inverse() @ T_cam_from_bone
        out["world_frame"] = camera.world_frame
        out["T_world_from_bone"] = T_world.as_matrix().tolist()
    p6 = Pose6.from_T_cam_from_bone(T_cam_from_bone)
    out["pose6"] = {
        "values": p6.as_array().tolist(),
        "order": getattr(p6, "order", "ZYX"),
        "note": "informative: fluo_common.transforms.Pose6.as_array() [alpha, beta, gamma (rad), "
                "tx, ty, tz (mm)] of T_cam_from_bone; the 4x4 matrices are the pose",
    }
    out.update(_plain(extra))
    return out


def _dumps(x: Any, indent: str = "") -> str:
    """JSON with one key per line and every list of numbers (a matrix row, a vector) on one line."""
    inner = indent + "  "
    if isinstance(x, dict):
        if not x:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(x, list) and x and all(isinstance(v, list) for v in x):
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in x) + "\n" + indent + "]"
    if isinstance(x, list) and any(isinstance(v, dict) for v in x):
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in x) + "\n" + indent + "]"
    return json.dumps(x)


def write_json(path: str | Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as JSON (matrix rows on one line; parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_dumps(_plain(data)) + "\n")
    return path
