"""Publishing serialised messages without rclpy's extra copy and with the GIL released.

``Publisher.publish(data: bytes)`` in rclpy 7.1 converts the bytes to a ``std::string`` (a full copy)
and keeps the GIL while Fast DDS copies the message into its history and hands it to the readers in
the process. For a 3.4 MB X-ray frame that is two copies (~1.5 ms) during which no other thread of
the graph runs Python. :class:`RawPublisher` calls ``rcl_publish_serialized_message`` of the C
library rclpy itself wraps, on the same ``rcl_publisher_t`` (rclpy exposes its address as
``handle.pointer``), with the bytes object's own buffer: one copy, done with the GIL released
(ctypes releases it around foreign calls). rcl does not keep the buffer after the call returns.

Falls back to ``publisher.publish`` (same bytes, same result) when the rcl library or the handle's
address is not available, or for anything that is not ``bytes``.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

__all__ = ["RawPublisher", "raw_publish_available"]


class _Allocator(ctypes.Structure):
    # rcutils_allocator_t: allocate, deallocate, reallocate, zero_allocate, state (not used to publish)
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


class _SerializedMessage(ctypes.Structure):
    # rcl_serialized_message_t = rcutils_uint8_array_t
    _fields_ = [("buffer", ctypes.c_void_p), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


def _load() -> tuple | None:
    """(rcl_publish_serialized_message, PyBytes_AsString, rcutils_reset_error or None) or None."""
    try:
        import rclpy

        names = ["librcl.so"]
        # the wheels keep librcl beside the interpreter's prefix (<venv>/lib); a sourced ROS has it on
        # the library path
        here = Path(rclpy.__file__).resolve().parents[3]
        names.insert(0, str(here / "librcl.so"))
        names.insert(1, str(Path(sys.prefix) / "lib" / "librcl.so"))
        lib = None
        for name in names:
            if os.sep in name and not Path(name).is_file():
                continue
            try:
                lib = ctypes.CDLL(name)
                break
            except OSError:
                continue
        if lib is None:
            return None
        fn = lib.rcl_publish_serialized_message
        fn.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage), ctypes.c_void_p]
        fn.restype = ctypes.c_int
        as_string = ctypes.pythonapi.PyBytes_AsString
        as_string.argtypes = [ctypes.py_object]
        as_string.restype = ctypes.c_void_p
        return fn, as_string, getattr(lib, "rcutils_reset_error", None)
    except (ImportError, OSError, AttributeError):
        return None


_API = _load()
_reset_error = _API[2] if _API is not None else None


def raw_publish_available() -> bool:
    """True when :class:`RawPublisher` publishes through rcl directly (else it falls back)."""
    return _API is not None


class RawPublisher:
    """``publish(data)`` for serialised messages of an rclpy publisher (see the module docstring).

    Parameters
    ----------
    publisher : rclpy.publisher.Publisher
        Created as usual (``node.create_publisher``); this object only publishes through it.
    """

    def __init__(self, publisher):
        self.publisher = publisher
        self.direct = _API is not None and hasattr(publisher.handle, "pointer")

    def publish(self, data) -> None:
        if not (self.direct and type(data) is bytes):
            self.publisher.publish(data)
            return
        fn, as_string, _ = _API
        msg = _SerializedMessage(as_string(data), len(data), len(data))
        with self.publisher.handle:  # the rcl publisher stays alive during the call
            ret = fn(self.publisher.handle.pointer, ctypes.byref(msg), None)
        if ret != 0:  # not RCL_RET_OK: nothing went out; rclpy publishes it, or raises rcl's error
            if _reset_error is not None:
                _reset_error()
            self.publisher.publish(data)
