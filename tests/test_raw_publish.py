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
