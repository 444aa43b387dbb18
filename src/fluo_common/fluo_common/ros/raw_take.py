"""Receiving a node's big messages on a thread of their own, their copies made with the GIL released.

A ``raw=True`` rclpy subscription hands its callback ``bytes``, but the take behind it copies a
3.4 MB X-ray frame three times (Fast DDS history -> a CDR buffer -> the serialised message -> the
bytes object) while it holds the GIL: in a ``--fast`` run the sync node spent about a quarter of its
time there, with every other node of the process waiting. :class:`RawReader` reads a few topics of a
node itself, on its own thread:

* it waits in ``rcl_wait`` (rclpy's wait set, GIL released); a ``raw`` topic is taken with
  ``rcl_take_serialized_message`` into a buffer of its own through ctypes (GIL released) and copied
  into a new ``bytes`` object with ``memmove`` (GIL released; the bytes object is made the way
  CPython's C API lets a new one be filled, see :class:`fluo_common.ros.messages.ImageCdr`); other
  topics are taken and deserialised by rclpy as an executor would;
* topics are read in the order given: before each message of a topic, everything already queued on
  the topics before it is handled (the sync reads pulses before images: the fluoroscopy replay sends
  each pulse before the images after it, and an image decided before its pulse is here goes unpaired);
* each callback runs holding ``lock``, the lock the node's executor callbacks hold too, so the node's
  logic stays single-threaded.

The subscriptions belong to a hidden helper node (``_<node>_raw_reader``, no parameter services) that
no executor spins: the node's own executor never takes from them. QoS, topics and types are the ones
given; the graph shows them as any subscription. Messages come in order, none skipped.

Where the rcl library, ctypes access to CPython's C API or rclpy's wait set is not available,
:class:`RawReader` falls back to ordinary subscriptions on the node (in the order given, which is the
order the executor takes ready messages in) whose callbacks hold ``lock`` too: the same messages, the
classic copies.
"""

from __future__ import annotations

import ctypes
import threading
from pathlib import Path

from fluo_common.ros.messages import _NEW_BYTES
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
        if _NEW_BYTES is None or not hasattr(_rclpy, "WaitSet"):
            return None
        new, as_string = _NEW_BYTES
        return {"take": take, "default_alloc": default_alloc, "init": init, "fini": fini, "reset": reset,
                "new": new, "as_string": as_string, "WaitSet": _rclpy.WaitSet}
    except (ImportError, OSError, AttributeError):
        return None


_API = _load()


class RawReader:
    """Reads ``topics`` of ``node`` on a thread of this object's (see the module docstring).

    Parameters
    ----------
    node : rclpy.node.Node
        The node the messages are for (its context and name; the fallback subscriptions live on it).
    topics : list of (msg_type, topic, qos, callback, raw)
        In priority order. ``callback`` gets ``bytes`` when ``raw``, else the message.
    lock : threading.RLock
        Held around every callback (the node's other callbacks hold it too).
    on_error : callable (Exception) -> None, optional
        A callback or take that raised (on the reader thread); the reader goes on with the next
        message. Default: the traceback is printed to stderr.

    Attributes
    ----------
    direct : bool
        True on the fast path (own thread, rcl take); False on the fallback subscriptions.
    subscriptions : dict
        topic -> rclpy subscription (``get_publisher_count()`` for readiness checks).
    """

    @property
    def helpers(self) -> list:
        """The hidden node that owns the subscriptions (none on the fallback path), for
        :func:`fluo_common.ros.ready.announce_endpoints`."""
        return [] if self._helper is None else [self._helper]

    def __init__(self, node, topics: list[tuple], *, lock, on_error=None):
        self._topics = list(topics)
        self._lock = lock
        self._on_error = on_error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._helper = None
        self._msg = None
        self.subscriptions: dict = {}
        self.direct = _API is not None
        if self.direct:
            try:
                self._start_direct(node)
            except Exception:  # anything missing in this rclpy: the ordinary subscriptions
                self._destroy_helper()
                self.subscriptions = {}
                self.direct = False
        if not self.direct:
            for msg_type, topic, qos, callback, raw in self._topics:
                self.subscriptions[topic] = node.create_subscription(msg_type, topic, self._locking(callback), qos,
                                                                     raw=raw)

    def _locking(self, callback):
        def call(msg):
            with self._lock:
                callback(msg)
        return call

    # ------------------------------------------------------------ fast path
    def _start_direct(self, node) -> None:
        from rclpy.node import Node

        self._context = node.context
        self._helper = Node(f"_{node.get_name()}_raw_reader", namespace=node.get_namespace(),
                            context=node.context, start_parameter_services=False, enable_rosout=False)
        for msg_type, topic, qos, _cb, raw in self._topics:
            self.subscriptions[topic] = self._helper.create_subscription(msg_type, topic, lambda _m: None, qos,
                                                                         raw=raw)
        self._wake = self._helper.create_guard_condition(lambda: None)  # close() interrupts the wait
        self._msg = _SerializedMessage()
        alloc = _API["default_alloc"]()
        if _API["init"](ctypes.byref(self._msg), 0, ctypes.byref(alloc)) != _RCL_RET_OK:
            _API["reset"]()
            self._msg = None
            raise RuntimeError("rcutils_uint8_array_init failed")
        self._thread = threading.Thread(target=self._run, name=f"raw-reader-{node.get_name()}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        subs = [self.subscriptions[t[1]] for t in self._topics]
        try:
            with self._context.handle, self._wake.handle:
                ws = _API["WaitSet"](len(subs), 1, 0, 0, 0, 0, self._context.handle)
                while not self._stop.is_set():
                    ws.clear_entities()
                    for sub in subs:
                        ws.add_subscription(sub.handle)
                    ws.add_guard_condition(self._wake.handle)
                    ws.wait(200_000_000)  # ns; the GIL is released while waiting
                    while not self._stop.is_set() and self._one_round(subs):
                        pass
        except Exception as exc:  # the context went away under us (shutdown): nothing more to read
            if not self._stop.is_set() and self._context.ok():
                self._report(exc)

    def _one_round(self, subs) -> bool:
        """Handle one message of the first topic that has one (everything queued before it comes
        first by construction: a topic is looked at only when those before it are empty)."""
        for sub, (msg_type, _topic, _qos, callback, raw) in zip(subs, self._topics, strict=True):
            try:
                msg = self._take(sub) if raw else self._take_message(sub, msg_type)
            except Exception as exc:
                self._report(exc)
                return True
            if msg is None:
                continue
            try:
                with self._lock:
                    callback(msg)
            except Exception as exc:
                self._report(exc)
            return True
        return False

    @staticmethod
    def _take_message(sub, msg_type):
        with sub.handle:
            got = sub.handle.take_message(msg_type, False)
        return None if got is None else got[0]

    def _take(self, sub) -> bytes | None:
        with sub.handle:
            ret = _API["take"](sub.handle.pointer, ctypes.byref(self._msg), None, None)
        if ret == _RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            _API["reset"]()
            return None
        if ret != _RCL_RET_OK:
            _API["reset"]()
            raise RuntimeError(f"rcl_take_serialized_message failed ({ret}) on {sub.topic_name}")
        n = int(self._msg.buffer_length)
        data = _API["new"](None, n)
        ctypes.memmove(_API["as_string"](data), self._msg.buffer, n)  # a foreign call: GIL released
        return data

    def _report(self, exc: Exception) -> None:
        if self._on_error is not None:
            self._on_error(exc)
        else:
            import traceback

            traceback.print_exception(exc)

    def close(self) -> None:
        """Stop the reader thread and free its buffer and helper node (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            try:
                self._wake.trigger()
            except Exception:
                pass
            self._thread.join(timeout=5.0)
            if not self._thread.is_alive() and self._msg is not None:
                _API["fini"](ctypes.byref(self._msg))
                self._msg = None
            self._thread = None
        self._destroy_helper()

    def _destroy_helper(self) -> None:
        if self._helper is not None:
            try:
                self._helper.destroy_node()
            except Exception:
                pass
            self._helper = None
