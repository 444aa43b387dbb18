"""The floor under a recorded ``--fast`` replay at full resolution: the image bytes' moves, and nothing else.

Three processes, as in ``fluo run --processes --record``, paced as ``--fast`` is (the replay at most
:data:`WINDOW` frames ahead of the recorder): a replay publishes ``n`` prebuilt serialised
full-resolution images (``RawPublisher``, as the fluoroscopy replay does); a sync takes each raw and publishes
it again the same way; a recorder takes both streams raw (as the recorder does), CRCs each message and writes
it to a file (the two passes over every byte that any MCAP recording with chunk CRCs makes).
No DICOM decoding, no pairing, no markers, no MCAP records: what is left is the DDS transport of the run's
three image hops (Fast DDS with the run's own profile: shared memory, 64 MB segment) and the recorder's
write. Its wall time and CPU time (every process) bound what the whole graph can reach on this machine:
``span / max(wall, cpu / cores)`` is the real-time factor these moves alone allow; the graph's own nodes do
the same moves with more work around them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import zlib
from pathlib import Path

ROWS, COLS = 1328, 1296


def _qos(n: int):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=n, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


#: Frames the replay may be ahead of the recorder (both of a frame's images received): paced as ``--fast`` is,
#: so that no history or shared-memory segment overflows (unpaced, 240 images sent at once ran 20-40 % slower).
WINDOW = 8


def _replay(n: int, ready, start, done, out, received) -> None:
    import numpy as np
    import rclpy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    from fluo_common.ros.raw_publish import RawPublisher

    rclpy.init()
    node = rclpy.create_node("floor_replay")
    raw = node.create_publisher(Image, "/floor/fluoro", _qos(n))
    pub = RawPublisher(raw)  # the replay's own way: serialised bytes, one copy, the GIL released
    m = Image()
    m.height, m.width, m.encoding, m.step = ROWS, COLS, "mono16", COLS * 2
    m.data = np.random.default_rng(0).integers(0, 4096, ROWS * COLS, dtype=np.uint16).tobytes()
    m = serialize_message(m)
    while raw.get_subscription_count() < 2:
        time.sleep(0.02)
    ready.set()
    start.wait()
    c0 = _cpu_s()
    for i in range(n):
        while i - received.value // 2 > WINDOW and not done.is_set():
            time.sleep(0.0002)
        pub.publish(m)
    done.wait(120)
    out.put(("replay", _cpu_s() - c0))
    node.destroy_node()
    rclpy.shutdown()


def _sync(n: int, ready, done, out) -> None:
    import rclpy
    from sensor_msgs.msg import Image

    from fluo_common.ros.raw_publish import RawPublisher

    rclpy.init()
    node = rclpy.create_node("floor_sync")
    raw = node.create_publisher(Image, "/floor/sync", _qos(n))
    pub = RawPublisher(raw)
    seen = [0]

    def on_image(data: bytes) -> None:
        pub.publish(data)  # raw in, raw out, as the sync republishes
        seen[0] += 1

    node.create_subscription(Image, "/floor/fluoro", on_image, _qos(n), raw=True)
    while raw.get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.02)
    ready.set()
    c0 = None
    while not done.is_set():
        rclpy.spin_once(node, timeout_sec=0.05)
        if c0 is None and seen[0]:
            c0 = _cpu_s()
    out.put(("sync", _cpu_s() - (c0 or _cpu_s())))
    node.destroy_node()
    rclpy.shutdown()


def _recorder(n: int, path: str, ready, done, out, received) -> None:
    import rclpy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("floor_recorder")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    stamps: list[float] = []
    c0 = [0.0]

    def on_image(data: bytes) -> None:
        if not stamps:
            c0[0] = _cpu_s()
        stamps.append(time.perf_counter())
        zlib.crc32(data)
        os.write(fd, data)
        received.value = len(stamps)

    node.create_subscription(Image, "/floor/fluoro", on_image, _qos(n), raw=True)
    node.create_subscription(Image, "/floor/sync", on_image, _qos(n), raw=True)
    ready.set()
    end = time.monotonic() + 120
    while len(stamps) < 2 * n and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    cpu = _cpu_s() - c0[0]
    os.close(fd)
    out.put(("recorder", cpu, len(stamps), (stamps[-1] - stamps[0]) if stamps else 0.0))
    done.set()
    node.destroy_node()
    rclpy.shutdown()


def byte_floor(n_frames: int, folder: Path, env: dict[str, str]) -> dict:
    """Move ``n_frames`` full-resolution images through the three image hops of a recorded run.

    Parameters
    ----------
    n_frames : int
        Images the replay publishes (the session's frame count).
    folder : Path
        Where the recorder's file goes (deleted afterwards).
    env : dict
        Environment for the three processes (``ROS_DOMAIN_ID``, the Fast DDS profile of ``--processes``).

    Returns
    -------
    dict
        ``frames``, ``messages_received`` (of ``2 * frames``), ``wall_s`` (first to last message at the
        recorder), ``cpu_s`` per process and ``cpu_total_s``, ``bytes``.
    """
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    ctx = mp.get_context("spawn")
    ready = [ctx.Event() for _ in range(3)]
    start, done, out, received = ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Value("q", 0, lock=False)
    path = str(folder / "byte_floor.bin")
    procs = [ctx.Process(target=_recorder, args=(n_frames, path, ready[0], done, out, received)),
             ctx.Process(target=_sync, args=(n_frames, ready[1], done, out)),
             ctx.Process(target=_replay, args=(n_frames, ready[2], start, done, out, received))]
    try:
        for p, r in zip(procs, ready, strict=True):
            p.start()
            if not r.wait(60):
                raise RuntimeError(f"byte floor: {p.name} did not get ready")
        time.sleep(0.5)
        start.set()
        results = [out.get(timeout=180) for _ in procs]
    finally:
        done.set()
        for p in procs:
            if p.pid is None:  # never started
                continue
            p.join(30)
            if p.is_alive():
                p.kill()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        Path(path).unlink(missing_ok=True)
    cpu = {r[0]: float(r[1]) for r in results}
    rec = next(r for r in results if r[0] == "recorder")
    return {"frames": n_frames, "messages_received": int(rec[2]), "wall_s": float(rec[3]), "cpu_s": cpu,
            "cpu_total_s": float(sum(cpu.values())), "bytes": 2 * n_frames * ROWS * COLS * 2}
