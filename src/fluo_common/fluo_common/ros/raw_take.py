"""Receiving serialised messages on a thread of their own, every copy made with the GIL released.

A ``raw=True`` rclpy subscription hands its callback ``bytes``, but the take behind it copies a
3.4 MB X-ray frame three times (Fast DDS history -> a CDR buffer -> the serialised message -> the
bytes object) while it holds the GIL: in a ``--fast`` run the sync node spent about a quarter of its
time there, with every other node of the process waiting. :class:`RawReader` waits for and takes the
messages of one topic itself, on its own thread:

* it waits in ``rcl_wait`` (rclpy's wait set, GIL released), takes with ``rcl_take_serialized_message``
  into a buffer of its own through ctypes (GIL released), and copies that into a new ``bytes`` object
  with ``memmove`` (GIL released; the bytes object is made the way CPython's C API lets a new one be
  filled, see :class:`fluo_common.ros.messages.ImageCdr`);
* then it calls ``callback(data)`` holding ``lock``, the lock the node's other callbacks hold, so the
  node's logic stays single-threaded.

The subscription belongs to a hidden helper node (``_<node>_raw_reader``, no parameter services) that
no executor spins: the node's own executor never takes from it. Its QoS, topic and type are the ones
given; the graph shows it as any subscription. Messages are delivered in order, none skipped.

Where the rcl library, ctypes access to CPython's C API or rclpy's wait set is not available,
:class:`RawReader` falls back to an ordinary ``raw=True`` subscription on the node whose callback
takes ``lock`` too: the same messages, the classic copies.
"""

from __future__ import annotations

import ctypes
import threading
from pathlib import Path

from fluo_common.ros.raw_publish import _SerializedMessage

__all__ = ["RawReader"]

_RCL_RET_OK = 0
_RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


class _RcutilsAllocator(ctypes.Structure):
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


def _load():
    """The C functions the fast path needs, or None."""
    try:
        import rclpy
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        lib = ctypes.CDLL(str(Path(rclpy.__file__).resolve().parents[3] / "librcl.so"))
        take = lib.rcl_take_serialized_message
        take.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage), ctypes.c_void_p, ctypes.c_void_p]
        take.restype = ctypes.c_int
        default_alloc = lib.rcutils_get_default_allocator
        default_alloc.restype = _RcutilsAllocator
        init = lib.rcutils_uint8_array_init
        init.argtypes = [ctypes.POINTER(_SerializedMessage), ctypes.c_size_t, ctypes.POINTER(_RcutilsAllocator)]
        init.restype = ctypes.c_int
        fini = lib.rcutils_uint8_array_fini
        fini.argtypes = [ctypes.POINTER(_SerializedMessage)]
        fini.restype = ctypes.c_int
        reset = lib.rcutils_reset_error
        new = ctypes.pythonapi.PyBytes_FromStringAndSize
        new.argtypes = [ctypes.c_void_p, ctypes.c_ssize_t]
        new.restype = ctypes.py_object
        as_string = ctypes.pythonapi.PyBytes_AsString
        as_string.argtypes = [ctypes.py_object]
        as_string.restype = ctypes.c_void_p
        if not hasattr(_rclpy, "WaitSet"):
            return None
        return {"take": take, "default_alloc": default_alloc, "init": init, "fini": fini, "reset": reset,
                "new": new, "as_string": as_string, "WaitSet": _rclpy.WaitSet}
    except (ImportError, OSError, AttributeError):
        return None


_API = _load()


class RawReader:
    """``callback(data: bytes)`` for every message on ``topic``, taken on a thread of this object's.

    Parameters
    ----------
    node : rclpy.node.Node
        The node the messages are for (its context and name; the fallback subscription lives on it).
    msg_type : type
        The message class (for matching; messages are not deserialised).
    topic : str
    qos : rclpy.qos.QoSProfile
    callback : callable (bytes) -> None
        Called in arrival order, holding ``lock``; an exception is passed to ``on_error`` and the
        reader goes on with the next message.
    lock : threading.RLock
        Held around ``callback`` (the node's other callbacks hold it too).
    on_error : callable (Exception) -> None, optional
        Default: the traceback is printed to stderr and the reader goes on.

    Attributes
    ----------
    direct : bool
        True on the fast path (own thread, rcl take); False on the fallback subscription.
    """

    def __init__(self, node, msg_type, topic: str, qos, callback, *, lock, on_error=None):
        self._callback = callback
        self._lock = lock
        self._on_error = on_error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._helper = None
        self.direct = _API is not None
        if self.direct:
            try:
                self._start_direct(node, msg_type, topic, qos)
            except Exception:  # anything missing in this rclpy: the ordinary subscription
                self._destroy_helper()
                self.direct = False
        if not self.direct:
            self.subscription = node.create_subscription(msg_type, topic, self._locked, qos, raw=True)

    # ------------------------------------------------------------ fast path
    def _start_direct(self, node, msg_type, topic: str, qos) -> None:
        from rclpy.node import Node

        self._context = node.context
        self._helper = Node(f"_{node.get_name()}_raw_reader", namespace=node.get_namespace(),
                            context=node.context, start_parameter_services=False,
                            enable_rosout=False)
        self.subscription = self._helper.create_subscription(msg_type, topic, lambda _m: None, qos, raw=True)
        self._wake = self._helper.create_guard_condition(lambda: None)  # close() interrupts the wait
        self._msg = _SerializedMessage()
        alloc = _API["default_alloc"]()
        if _API["init"](ctypes.byref(self._msg), 0, ctypes.byref(alloc)) != _RCL_RET_OK:
            _API["reset"]()
            raise RuntimeError("rcutils_uint8_array_init failed")
        self._thread = threading.Thread(target=self._run, name=f"raw-reader{topic.replace('/', '-')}",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            with self._context.handle, self.subscription.handle, self._wake.handle:
                ws = _API["WaitSet"](1, 1, 0, 0, 0, 0, self._context.handle)
                while not self._stop.is_set():
                    ws.clear_entities()
                    ws.add_subscription(self.subscription.handle)
                    ws.add_guard_condition(self._wake.handle)
                    ws.wait(200_000_000)  # ns; the GIL is released while waiting
                    while not self._stop.is_set():
                        data = self._take()
                        if data is None:
                            break
                        self._locked(data)
        except Exception as exc:  # the context went away under us (shutdown): nothing more to read
            if not self._stop.is_set() and self._context.ok():
                self._report(exc)

    def _take(self) -> bytes | None:
        with self.subscription.handle:
            ret = _API["take"](self.subscription.handle.pointer, ctypes.byref(self._msg), None, None)
        if ret == _RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            _API["reset"]()
            return None
        if ret != _RCL_RET_OK:
            _API["reset"]()
            raise RuntimeError(f"rcl_take_serialized_message failed ({ret}) on {self.subscription.topic_name}")
        n = int(self._msg.buffer_length)
        data = _API["new"](None, n)
        ctypes.memmove(_API["as_string"](data), self._msg.buffer, n)  # a foreign call: GIL released
        return data

    # ------------------------------------------------------------ both paths
    def _locked(self, data: bytes) -> None:
        try:
            with self._lock:
                self._callback(data)
        except Exception as exc:
            if self._thread is None:
                raise  # the fallback: the executor reports it as any callback error
            self._report(exc)

    def _report(self, exc: Exception) -> None:
        if self._on_error is not None:
            self._on_error(exc)
        else:
            import traceback

            traceback.print_exception(exc)

    def get_publisher_count(self) -> int:
        return self.subscription.get_publisher_count()

    def close(self) -> None:
        """Stop the reader thread and free its buffer and helper node (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            try:
                self._wake.trigger()
            except Exception:
                pass
            self._thread.join(timeout=5.0)
            if not self._thread.is_alive() and self._msg.buffer:
                _API["fini"](ctypes.byref(self._msg))
            self._thread = None
        self._destroy_helper()

    def _destroy_helper(self) -> None:
        if self._helper is not None:
            try:
                self._helper.destroy_node()
            except Exception:
                pass
            self._helper = None
