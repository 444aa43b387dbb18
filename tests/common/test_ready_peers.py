"""``ready`` waits for the peers the runner names (issue 15, ``fluo run --processes``): each node announces its
endpoints on ``/fluo/endpoints`` once built, and a node says ``ready`` once every named peer is built and each
link they share is matched from its own end, its writers included. Real rclpy and Fast DDS, two participants
(two contexts) on a private domain."""

from __future__ import annotations

import time

import pytest
from _graph_helpers import domain_id

pytestmark = pytest.mark.ros


@pytest.fixture
def contexts():
    import rclpy

    dom = domain_id()
    made = []
    for _ in range(2):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=dom)
        made.append(ctx)
    yield made
    for ctx in made:
        ctx.try_shutdown()


def _node(name, ctx):
    import rclpy

    return rclpy.create_node(name, context=ctx)


def test_a_node_waits_for_a_named_peer_until_it_is_built_and_both_ends_match(contexts):
    from visualization_msgs.msg import MarkerArray

    from fluo_common.ros.qos import deep_qos, qos_for
    from fluo_common.ros.ready import PeerWait, announce_endpoints

    consumer = _node("initializer", contexts[0])
    sub = consumer.create_subscription(MarkerArray, "/sync/markers", lambda _m: None, deep_qos("/sync/markers", 64))
    announce_endpoints(consumer)
    waiting = PeerWait(consumer, ["sync"], timeout_s=30.0)
    assert waiting.pending() == ["sync (not built)"]
    producer = _node("sync", contexts[1])
    pub = producer.create_publisher(MarkerArray, "/sync/markers", qos_for("/sync/markers"))
    time.sleep(1.0)  # built, discovered, but it has not said what it reads and writes: not yet
    assert waiting.pending() == ["sync (not built)"] and not waiting.done()
    announce_endpoints(producer)
    t0 = time.monotonic()
    assert waiting.wait() == [] and waiting.finished
    assert sub.get_publisher_count() == 1, "the reader's end of the link is matched"
    # the writer's end: the producer waits for its named peer too, and then its writer knows the reader
    writer_wait = PeerWait(producer, ["initializer"], timeout_s=30.0)
    assert writer_wait.wait() == []
    assert pub.get_subscription_count() == 1, "the writer's end of the link is matched"
    assert time.monotonic() - t0 < 10.0
    consumer.destroy_node()
    producer.destroy_node()


def test_a_peer_that_never_comes_ends_the_wait_at_its_bound_with_what_was_missing(contexts):
    from fluo_common.ros.ready import PeerWait

    node = _node("segmentation", contexts[0])
    t0 = time.monotonic()
    left = PeerWait(node, ["ghost", "segmentation"], timeout_s=0.5).wait()
    assert left == ["ghost (not built)"]  # (itself is never waited for)
    assert 0.5 <= time.monotonic() - t0 < 5.0
    assert PeerWait(node, []).done()  # no peers named: nothing to wait for (one process, a node run alone)
    node.destroy_node()


def test_the_announcement_names_contract_topics_only_and_helper_nodes(contexts):
    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import Image

    from fluo_common.ros.qos import qos_for
    from fluo_common.ros.ready import ENDPOINTS_TOPIC, announce_endpoints, progress_qos

    node = _node("sync", contexts[0])
    helper = _node("_sync_raw_reader", contexts[0])
    node.create_publisher(Image, "/sync/image", qos_for("/sync/image"))
    node.create_publisher(Image, "/not/ours", qos_for("/sync/image"))
    helper.create_subscription(Image, "/fluoro/image", lambda _m: None, qos_for("/fluoro/image"))
    got = []
    reader = _node("reader", contexts[1])
    reader.create_subscription(DiagnosticStatus, ENDPOINTS_TOPIC, got.append, progress_qos(10))
    announce_endpoints(node, "sync", also=[helper])
    announce_endpoints(node, "sync", also=[helper])  # once per node
    import rclpy

    ex = rclpy.executors.SingleThreadedExecutor(context=contexts[1])
    ex.add_node(reader)
    deadline = time.monotonic() + 10.0
    while not got and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.1)
    assert len(got) == 1, "a late joiner reads the one latched announcement"
    vals = {kv.key: kv.value for kv in got[0].values}
    assert got[0].name == "sync" and got[0].hardware_id == "/sync"
    assert vals == {"reads": "/fluoro/image", "writes": "/sync/image", "nodes": "/sync,/_sync_raw_reader"}
    ex.remove_node(reader)
    for n in (node, helper, reader):
        n.destroy_node()
