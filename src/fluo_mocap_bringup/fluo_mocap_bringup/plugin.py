"""What bringup plugs into its own application: its roles and verbs (entry points of its ``setup.py``).

Bringup registers itself the way every stage does (:mod:`fluo_common.plugins`), so ``fluo`` and the
runner treat all packages alike. The role names here are the ones the runner itself depends on (the
replays it paces, the sync whose progress ends a run, the recorder it closes): they are written once,
here, and ``setup.py`` names its entry points after them.

Light on purpose: nothing here imports rclpy or a node module.
"""

from __future__ import annotations

from fluo_common.plugins import ORDER_RECORDER, ORDER_REPLAY, ORDER_SYNC, CommandSpec, RoleSpec

__all__ = [
    "BAG_VERB",
    "DEMO_VERB",
    "EVAL_VERB",
    "FLUORO_REPLAY",
    "FLUORO_REPLAY_ROLE",
    "INFO_VERB",
    "MOCAP_REPLAY",
    "MOCAP_REPLAY_ROLE",
    "PHANTOM_VERB",
    "RECORDER",
    "RECORDER_BACKLOG_IMAGES",
    "RECORDER_ROLE",
    "REPLAY_ROLES",
    "RUNNER",
    "RUN_VERB",
    "SYNC",
    "SYNC_ROLE",
]

#: Role of the MoCap replay (C3D -> /mocap/markers, /fluoro/exposure, /clock).
MOCAP_REPLAY = "mocap_replay"
#: Role of the fluoroscopy replay (DICOM -> /fluoro/image, /fluoro/camera_info).
FLUORO_REPLAY = "fluoro_replay"
#: Role of the sync node (/sync/*).
SYNC = "sync"
#: Role of the MCAP recorder.
RECORDER = "recorder"
#: Name the runner's own monitor announces on /fluo/progress (not a role of the graph).
RUNNER = "runner"
#: Roles that produce the streams, in the order they start; a run ends when they (and the sync) are done.
REPLAY_ROLES = (MOCAP_REPLAY, FLUORO_REPLAY)

MOCAP_REPLAY_ROLE = RoleSpec(
    node="fluo_mocap_bringup.nodes.mocap_replay_node:MocapReplayNode",
    order=ORDER_REPLAY,
    help="C3D markers and exposure pulses, and /clock",
)
FLUORO_REPLAY_ROLE = RoleSpec(
    node="fluo_mocap_bringup.nodes.fluoro_replay_node:FluoroReplayNode",
    order=ORDER_REPLAY + 1,
    help="DICOM fluoroscopy frames and the nominal camera",
)
SYNC_ROLE = RoleSpec(
    node="fluo_mocap_bringup.nodes.sync_node:SyncNode",
    order=ORDER_SYNC,
    help="pairs images with exposure pulses, markers at the exposure instant (/sync/*)",
    reads_mocap=True,
    # /sync/markers goes out with every /sync/image and is cheap for the runner to follow
    frame_topics=("/fluoro/image", "/sync/markers"),
)
#: ``fluo run --fast`` backpressure of the recorder (issue 15): the MoCap replay holds back while more image
#: messages than this wait for the recorder's writer thread. Its queue is bounded in bytes
#: (``RecorderConfig.max_queue_mb``, 512 MB: 150 full-resolution frames); a 16 s full-resolution walk overflowed
#: it by 75 messages before the recorder paced the replay. 24 images are ~80 MB at full resolution.
RECORDER_BACKLOG_IMAGES = 24
RECORDER_ROLE = RoleSpec(
    node="fluo_mocap_bringup.ros.recorder:RecorderNode",
    order=ORDER_RECORDER,
    help="MCAP recorder of every contract topic (added by --record)",
    optional=True,
    process_module="fluo_mocap_bringup.nodes.recorder_node",
    reads_mocap=True,
    fast_backlog=RECORDER_BACKLOG_IMAGES,
)

INFO_VERB = CommandSpec("fluo_mocap_bringup.cli.info", "what a C3D, DICOM, volume or session holds")
PHANTOM_VERB = CommandSpec("fluo_mocap_bringup.cli.phantom", "generate a phantom session with ground truth")
RUN_VERB = CommandSpec("fluo_mocap_bringup.ros.runner", "run the graph over a session (launch-free)")
BAG_VERB = CommandSpec("fluo_mocap_bringup.ros.bag_cli", "MCAP bags: play, record, info, recover")
EVAL_VERB = CommandSpec("fluo_mocap_bringup.cli.evaluate", "evaluate a stage against phantom truth")
DEMO_VERB = CommandSpec("fluo_mocap_bringup.cli.demo", "set up a phantom session, run the graph, write a report")
