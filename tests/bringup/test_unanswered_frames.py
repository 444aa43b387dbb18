"""Every frame a node's input carried gets its output or a stated reason, else the run counts it lost (issue 15:
a ``--processes`` benchmark run had 5 frames with neither an ``/init/pose`` nor a refusal and said
``dropped: 0``). The accounting alone, on summaries made by hand; the graph tests check it on real runs."""

from __future__ import annotations

from fluo_mocap_bringup.ros.runner.summary import add_unanswered, answered, frame_arrivals

TOPICS = {"sync": ("/fluoro/image", "/sync/markers"), "initializer": ("/sync/markers", "/init/pose"),
          "segmentation": ("/sync/image", "/segment/mask"), "registration": ("/init/pose", "/register/pose")}


def _arr(indices) -> dict[int, int]:
    return {int(i): 1000 + int(i) for i in indices}


def _out(nodes: dict, dropped_detail: dict | None = None) -> dict:
    detail = dict(dropped_detail or {})
    return {"nodes": nodes, "dropped_detail": detail, "dropped": sum(detail.values())}


def _run(nodes, arrivals, dropped_detail=None, already=None) -> dict:
    out = _out(nodes, dropped_detail)
    add_unanswered(out, TOPICS, arrivals, already=already)
    return out


def test_a_frame_with_neither_output_nor_reason_is_lost_and_named():
    arrivals = {"/sync/markers": _arr(range(10)), "/init/pose": _arr([0, 1, 2, 4, 5, 6, 8]),
                "/register/pose": _arr([0, 1, 2, 4, 5, 6, 8])}
    nodes = {"initializer": {"answered_frames": {"3": "missing markers: LKNE"}},
             "registration": {"answered_frames": {}}}
    out = _run(nodes, arrivals)
    assert out["unanswered_frames"] == {"initializer": [7, 9]}
    assert out["dropped"] == 2 and out["dropped_detail"] == {"initializer (unanswered)": 2}


def test_every_frame_answered_counts_nothing():
    arrivals = {"/sync/markers": _arr(range(6)), "/init/pose": _arr([0, 1, 2, 3]),
                "/register/pose": _arr([0, 2, 3])}
    nodes = {"initializer": {"answered_frames": {"4": "no camera pose", "5": "missing markers: LKNE"}},
             "registration": {"answered_frames": {"1": "the bone left the image"}}}
    out = _run(nodes, arrivals)
    assert out["unanswered_frames"] == {} and out["dropped"] == 0 and out["dropped_detail"] == {}


def test_frames_already_counted_lost_are_not_counted_twice():
    arrivals = {"/sync/image": _arr(range(8)), "/segment/mask": _arr([0, 1, 2, 5, 6])}
    # segmentation dropped 3 and 4 from its full queue (its own ``dropped``, named); 7 was lost to a restart
    nodes = {"segmentation": {"dropped_indices": [3, 4], "dropped": 2}}
    out = _run(nodes, arrivals, dropped_detail={"segmentation": 2}, already={"segmentation": [7]})
    assert out["unanswered_frames"] == {} and out["dropped"] == 2
    # without the restart's list, 7 is lost here
    out = _run(nodes, arrivals, dropped_detail={"segmentation": 2})
    assert out["unanswered_frames"] == {"segmentation": [7]} and out["dropped"] == 3


def test_a_count_without_indices_is_not_counted_twice():
    # the sync says it dropped 2 inputs without naming them: 2 of the 3 images without markers are those
    arrivals = {"/fluoro/image": _arr(range(10)), "/sync/markers": _arr([0, 1, 2, 3, 4, 5, 6])}
    nodes = {"sync": {"dropped": 2, "unpaired_images": []}}
    out = _run(nodes, arrivals, dropped_detail={"sync inputs": 2})
    assert out["unanswered_frames"] == {"sync": [7, 8, 9]}
    assert out["dropped"] == 3 and out["dropped_detail"]["sync (unanswered)"] == 1


def test_unpaired_images_are_answered_and_a_missing_summary_is_not_judged():
    arrivals = {"/fluoro/image": _arr(range(5)), "/sync/markers": _arr([1, 2, 3]), "/init/pose": _arr([])}
    nodes = {"sync": {"unpaired_images": [0, 4]}, "initializer": {"error": "no summary written"}}
    out = _run(nodes, arrivals)
    assert out["unanswered_frames"] == {} and out["dropped"] == 0
    assert answered({"unpaired_images": [0, 4], "answered_frames": {"7": "x"}}) == {0, 4, 7}


def test_fast_image_topics_stand_in():
    """--fast: the runner does not follow the image topics; /sync/markers (or the sync's publish times) and
    the fluoroscopy replay's publish times give their indices."""
    summaries = {"fluoro_replay": {"image_publish_wall_ns": {"0": 5, "1": 6}},
                 "sync": {"sync_publish_wall_ns": {"0": 7, "1": 8}}}
    got = frame_arrivals({"/sync/markers": {0: 9}}, summaries)
    assert got["/sync/image"] == {0: 9} and got["/fluoro/image"] == {0: 5, 1: 6}
    got = frame_arrivals({}, summaries)
    assert got["/sync/image"] == {0: 7, 1: 8}


def test_a_frame_lost_upstream_is_counted_once():
    # segmentation failed frame 2 in its worker (no mask): lost there; the registration lists it as never ready
    # (waiting for its mask), a stated reason, so it is not counted a second time
    arrivals = {"/sync/image": _arr(range(4)), "/segment/mask": _arr([0, 1, 3]),
                "/init/pose": _arr(range(4)), "/register/pose": _arr([0, 1, 3])}
    nodes = {"segmentation": {"dropped_indices": []},
             "registration": {"answered_frames": {}, "never_ready": [{"index": 2, "waiting_for": ["mask"]}]}}
    out = _run(nodes, arrivals)
    assert out["unanswered_frames"] == {"segmentation": [2]} and out["dropped"] == 1


def test_a_callback_that_raised_is_not_counted_twice():
    arrivals = {"/sync/markers": _arr(range(3)), "/init/pose": _arr([0, 2])}
    out = _out({"initializer": {"answered_frames": {}}}, {"callback errors": 1})
    out["executor_errors"] = ["initializer: ValueError: MarkerArray holds label 'RKNE' twice"]
    add_unanswered(out, TOPICS, arrivals)
    assert out["unanswered_frames"] == {"initializer": [1]} and out["dropped"] == 1


def test_a_run_cut_short_names_its_frames_in_flight_without_counting_them_lost():
    arrivals = {"/init/pose": _arr(range(5)), "/register/pose": _arr([0, 1])}
    out = _out({"registration": {"answered_frames": {}}})
    add_unanswered(out, TOPICS, arrivals, cut_short="timeout")
    assert out["unanswered_frames"] == {"registration": [2, 3, 4]}
    assert out["dropped"] == 0 and out["cut_short"] == "timeout"
