"""What fluo_segment plugs into the application (entry points of its ``setup.py``).

Light on purpose: the application imports this module to list roles and verbs, so it names the node
(torch, nnU-Net), the CLI and the evaluation as strings and imports nothing but
:mod:`fluo_common.plugins`.
"""

from __future__ import annotations

from fluo_common.plugins import ORDER_SEGMENTATION, CommandSpec, RoleSpec

__all__ = ["FAST_BACKLOG", "GRAPH_QUEUE_SIZE", "SEGMENTATION_ROLE", "SEGMENT_EVAL", "SEGMENT_VERB"]

#: Frames the node's worker queue holds in the graph: the sync releases the images that waited for its
#: clock lock (up to ~1.6 s of frames) in one burst; a 4-deep queue would drop half of them in every
#: real-time run. In ``--fast`` the replay's window (1.25-1.5 s of MoCap: ~22 frames of a 15 Hz phantom,
#: up to 45 of a 30 Hz cine) and that burst come on top of :data:`FAST_BACKLOG`: 28 frames waited at most
#: in a 2 s phantom walk paced by the registration; a real 30 Hz cine (issue 17) overflowed a 48-deep
#: queue by 4 frames with ``--processes``, hence 96 (the reader's history matches it).
GRAPH_QUEUE_SIZE = 96
#: ``fluo run --fast``: frames that may wait here before the MoCap replay holds back (issue 15).
FAST_BACKLOG = 4

#: Role ``segmentation``: the femur mask of every synchronised image (/segment/mask).
SEGMENTATION_ROLE = RoleSpec(
    node="fluo_segment.nodes.segmentation_node:SegmentationNode",
    order=ORDER_SEGMENTATION,
    help="femur segmentation, nnU-Net v2 or the classical baseline (/segment/mask)",
    params={"queue_size": GRAPH_QUEUE_SIZE},
    fast_backlog=FAST_BACKLOG,
    frame_topics=("/sync/image", "/segment/mask"),
)

#: ``fluo segment dataset|train|predict``.
SEGMENT_VERB = CommandSpec("fluo_segment.cli", "nnU-Net v2 dataset export, training, prediction")

#: ``fluo eval segment SESSION --model MODEL_DIR``.
SEGMENT_EVAL = CommandSpec("fluo_segment.evaluate", "femur segmentation Dice / HD95 (thesis 3.3)")
