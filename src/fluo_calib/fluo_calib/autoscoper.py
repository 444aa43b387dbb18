"""Real X-ray camera calibrations in Autoscoper's "MayaCam 2.0" text format, converted to the
project's camera model and back.

The format (written by XMALab, read by Autoscoper)::

    image size
    <a>,<b>                      # both 1760 in the sample files; see below
    <blank>
    camera matrix
    fx,0,cx
    0,fy,cy
    0,0,1
    <blank>
    rotation
    r00,r01,r02                  # three rows of R
    ...
    <blank>
    translation
    tx                           # one value per line, mm
    ty
    tz

Interpretation (XMALab uses OpenCV): ``R, t`` are the OpenCV extrinsics, ``p_cv = R X + t`` with
``X`` in the lab (world) frame, and ``u = fx x/z + cx``, ``v = fy y/z + cy`` with the pixel origin at
the top-left corner, rows down. That is exactly our ``cam_cv`` frame and :class:`Intrinsics`, so the
conversion is ``T_cam_from_world = T_cam_from_cam_cv @ (R, t)``. Autoscoper's own loader flips to
its OpenGL-style frame (negates x and z, ``cy -> H - 1 - cy``); we do not need that. The Autoscoper
documentation calls the two size numbers "height, width" while its loader uses the first as the
width; the sample images are square, so we keep the loader's order (width first) and say so.

The permutation between ``cam_cv`` and ``cam`` has entries 0 and +-1 only, so the round trip file ->
(Intrinsics, RigidTransform) -> file reproduces every number bit for bit; numbers are written with
Python's shortest round-trip ``repr``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_common.camera import Intrinsics, T_cam_cv_from_cam, T_cam_from_cam_cv
from fluo_common.transforms import RigidTransform

__all__ = ["MayaCam", "format_mayacam", "parse_mayacam", "read_mayacam", "write_mayacam"]

_SECTIONS = ("image size", "camera matrix", "rotation", "translation")


@dataclass(frozen=True)
class MayaCam:
    """A MayaCam 2.0 camera in the project's model.

    Attributes
    ----------
    intrinsics : Intrinsics
    T_cam_from_world : RigidTransform
        Thesis camera frame ``cam`` from the lab frame (named ``world_frame``).
    """

    intrinsics: Intrinsics
    T_cam_from_world: RigidTransform

    @property
    def T_cam_cv_from_world(self) -> RigidTransform:
        return T_cam_cv_from_cam() @ self.T_cam_from_world

    @property
    def source_position_mm(self) -> np.ndarray:
        """X-ray source (camera centre) in the lab frame."""
        return self.T_cam_from_world.inverse().t_mm


def _numbers(line: str, path: str, section: str, n: int) -> list[float]:
    parts = [p for p in line.replace(" ", "").split(",") if p != ""]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{path}: section '{section}': cannot read numbers from {line!r}") from None
    if len(vals) != n:
        raise ValueError(f"{path}: section '{section}': expected {n} numbers per line, got {line!r}")
    return vals


def parse_mayacam(text: str, *, path: str = "<text>", world_frame: str = "mocap") -> MayaCam:
    """Parse MayaCam 2.0 text (see the module notes for the conventions)."""
    lines = [ln.strip() for ln in text.replace("\r\n", "\n").replace("\r", "\n").split("\n")]
    blocks: dict[str, list[str]] = {}
    cur = None
    for ln in lines:
        if ln.lower() in _SECTIONS:
            cur = ln.lower()
            blocks[cur] = []
        elif ln and cur is not None:
            blocks[cur].append(ln)
        elif ln:
            raise ValueError(f"{path}: not a MayaCam 2.0 file (first line {ln!r}; expected 'image size')")
    for s in _SECTIONS:
        if s not in blocks:
            raise ValueError(f"{path}: section '{s}' is missing (not a MayaCam 2.0 file)")
    size = _numbers(blocks["image size"][0], path, "image size", 2) if blocks["image size"] else []
    if len(blocks["camera matrix"]) != 3 or len(blocks["rotation"]) != 3 or len(blocks["translation"]) != 3:
        raise ValueError(f"{path}: 'camera matrix' and 'rotation' need 3 rows and 'translation' 3 values")
    K = np.array([_numbers(r, path, "camera matrix", 3) for r in blocks["camera matrix"]])
    R = np.array([_numbers(r, path, "rotation", 3) for r in blocks["rotation"]])
    t = np.array([_numbers(r, path, "translation", 1)[0] for r in blocks["translation"]])
    try:
        intr = Intrinsics.from_K(K, width_px=int(size[0]), height_px=int(size[1]))
        T_cv = RigidTransform(R, t, "cam_cv", world_frame)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return MayaCam(intr, T_cam_from_cam_cv() @ T_cv)


def read_mayacam(path: str | Path, *, world_frame: str = "mocap") -> MayaCam:
    path = Path(path)
    return parse_mayacam(path.read_text(), path=str(path), world_frame=world_frame)


def _f(x: float) -> str:
    x = float(x)
    if x == 0.0:
        return "0"
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def format_mayacam(cam: MayaCam) -> str:
    """MayaCam 2.0 text of ``cam`` (inverse of :func:`parse_mayacam`)."""
    i = cam.intrinsics
    T_cv = cam.T_cam_cv_from_world
    K = i.K
    out = ["image size", f"{_f(i.width_px)},{_f(i.height_px)}", "", "camera matrix"]
    out += [",".join(_f(v) for v in row) for row in K]
    out += ["", "rotation"] + [",".join(_f(v) for v in row) for row in T_cv.R]
    out += ["", "translation"] + [_f(v) for v in T_cv.t_mm]
    return "\n".join(out) + "\n"


def write_mayacam(cam: MayaCam, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(format_mayacam(cam))
    return path
