"""Import order of the two SWIG-wrapped libraries the project uses, ezc3d and SimpleITK.

Both register SWIG proxies for ``std::vector<double>`` and friends in SWIG's shared type table; the
first module to register wins. When SimpleITK (also imported by nnU-Net) comes first, ezc3d's
``Parameter.set`` overloads no longer accept Python lists: writing a C3D then fails with a
``Parameter_set`` TypeError or aborts the interpreter (``free(): invalid pointer``). With ezc3d first,
both work (checked: C3D write, NIfTI write/read, DICOM series look-up). Every module that imports
SimpleITK or nnunetv2 calls :func:`preload_swig_modules` first.
"""

from __future__ import annotations

__all__ = ["preload_swig_modules"]


def preload_swig_modules() -> None:
    """Import ezc3d before SimpleITK can be imported (idempotent, cheap)."""
    import ezc3d  # noqa: F401
