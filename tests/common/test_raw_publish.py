"""RawPublisher: serialised messages through rcl directly (one copy, GIL released), the same messages as
rclpy's ``publish``, received by an ordinary subscriber over real Fast DDS."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from _ros import spin_until

pytestmark = pytest.mark.ros


def test_raw_publisher_sends_what_rclpy_would(ctx):
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from fluo_common.ros.messages import image_to_cdr, msg_to_image
    from fluo_common.ros.qos import qos_for
    from fluo_common.ros.raw_publish import RawPublisher, raw_publish_available

    assert raw_publish_available()  # the wheels' librcl is found beside rclpy
    import rclpy

    node = rclpy.create_node("raw_pub_test", context=ctx)
    got_raw, got_msg = [], []
    node.create_subscription(Image, "/fluoro/image", got_raw.append, qos_for("/fluoro/image"), raw=True)
    node.create_subscription(Image, "/fluoro/image", got_msg.append, qos_for("/fluoro/image"))
    pub = RawPublisher(node.create_publisher(Image, "/fluoro/image", qos_for("/fluoro/image")))
    assert pub.direct
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        assert spin_until(ex, lambda: pub.publisher.get_subscription_count() == 2)
        rng = np.random.default_rng(1)
        frames = [rng.integers(0, 4096, size=(64, 80), dtype=np.uint16) for _ in range(5)]
        datas = [image_to_cdr(f, 10**9 + k, frame="xray_detector", index=k) for k, f in enumerate(frames)]
        # from another thread while the executor waits: the call releases the GIL inside rcl
        th = threading.Thread(target=lambda: [pub.publish(d) for d in datas[:4]])
        th.start()
        assert spin_until(ex, lambda: len(got_raw) >= 4 and len(got_msg) >= 4)
        th.join()
        img = Image()
        img.height, img.width = 2, 3
        img.encoding, img.step, img.data = "mono8", 3, bytes(6)
        pub.publish(img)  # a message object goes through rclpy's own publish
        pub.publish(datas[4])
        assert spin_until(ex, lambda: len(got_raw) == 6 and len(got_msg) == 6)
    finally:
        ex.shutdown()
        node.destroy_node()
    assert got_raw[:4] == datas[:4] and got_raw[5] == datas[4]
    for k in (0, 3):
        arr, stamp, index = msg_to_image(got_msg[k])
        assert np.array_equal(arr, frames[k]) and stamp == 10**9 + k and index == k
    assert (got_msg[4].height, got_msg[4].width) == (2, 3)


@pytest.mark.parametrize("direct", [True, False])
def test_raw_reader_delivers_every_message_in_order_under_the_lock(ctx, monkeypatch, direct):
    """RawReader: its own thread and rcl take (direct) or ordinary subscriptions (fallback); either way
    every message of each topic in order, byte for byte, each callback holding the node's lock. Direct:
    whatever is queued on the first topic (pulses) is handled before the next message of the second
    (images); a callback that raises is reported and the next message still comes."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image, TimeReference

    import fluo_common.ros.raw_take as raw_take
    from fluo_common.ros.messages import image_to_cdr, time_reference_to_msg
    from fluo_common.ros.qos import qos_for
    from fluo_common.ros.raw_publish import RawPublisher

    if not direct:
        monkeypatch.setattr(raw_take, "_API", None)
    node = rclpy.create_node("raw_reader_test", context=ctx)
    lock = threading.RLock()
    order, images, held, errors = [], [], [], []

    def on_pulse(msg):
        held.append(lock._is_owned())
        order.append(msg.source)

    def on_image(data):
        held.append(lock._is_owned())
        if len(images) == 2 and not errors:
            errors.append("raised once")
            raise ValueError("a bad message")
        images.append(data)
        order.append("image")

    reader = raw_take.RawReader(node, [
        (TimeReference, "/fluoro/exposure", qos_for("/fluoro/exposure"), on_pulse, False),
        (Image, "/fluoro/image", qos_for("/fluoro/image"), on_image, True),
    ], lock=lock, on_error=lambda exc: errors.append(str(exc)))
    assert reader.direct is direct
    pulses = node.create_publisher(TimeReference, "/fluoro/exposure", qos_for("/fluoro/exposure"))
    pub = RawPublisher(node.create_publisher(Image, "/fluoro/image", qos_for("/fluoro/image")))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    rng = np.random.default_rng(2)
    datas = [image_to_cdr(rng.integers(0, 4096, size=(48, 40), dtype=np.uint16), 10**9 + k, frame="x", index=k)
             for k in range(8)]
    try:
        assert spin_until(ex, lambda: all(s.get_publisher_count() == 1 for s in reader.subscriptions.values()))
        with lock:  # the reader waits for the lock: everything below is queued when it goes on
            for k, d in enumerate(datas):
                pub.publish(d)
                pulses.publish(time_reference_to_msg(10**9 + k, source=f"pulse#{k}"))
        if direct:  # the executor never takes from the reader's subscriptions
            assert spin_until(ex, lambda: len(images) == 7 and len(order) == 15, timeout_s=10.0)
        else:
            with pytest.raises(ValueError, match="a bad message"):  # the executor reports it
                spin_until(ex, lambda: len(images) == 7, timeout_s=10.0)
            assert spin_until(ex, lambda: len(images) == 7 and len(order) == 15, timeout_s=10.0)
    finally:
        reader.close()
        reader.close()  # idempotent
        ex.shutdown()
        node.destroy_node()
    assert images == datas[:2] + datas[3:] and all(held)
    assert [o for o in order if o != "image"] == [f"pulse#{k}" for k in range(8)]
    if direct:
        assert errors == ["raised once", "a bad message"]
        # the reader took at most one message before it waited for the lock; then every queued pulse
        # came before the next image
        rest = order[1:] if order[0] == "image" else order
        assert rest[:8] == [f"pulse#{k}" for k in range(8)] and rest[8:] == ["image"] * len(rest[8:])
        assert not any(t.name.startswith("raw-reader") for t in threading.enumerate())
