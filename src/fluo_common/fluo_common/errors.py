"""Errors that name where bad input is: the file and, inside it, the field."""

from __future__ import annotations

from pathlib import Path

__all__ = ["FieldError"]


class FieldError(ValueError):
    """A file is missing or malformed; the message starts with the file and the field.

    Parameters
    ----------
    path : Path or str
    field_name : str or None
        The field inside the file (None: the file as a whole).
    message : str
    """

    def __init__(self, path: Path | str, field_name: str | None, message: str):
        where = f"{path}" + (f": field '{field_name}'" if field_name else "")
        super().__init__(f"{where}: {message}")
