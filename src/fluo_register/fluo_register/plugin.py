"""What fluo_register plugs into the application (entry points of its ``setup.py``).

Light on purpose: the application imports this module to list roles and verbs, so it names the node,
the CLI and the evaluation as strings and imports nothing but :mod:`fluo_common.plugins`.
"""

from __future__ import annotations

from fluo_common.plugins import ORDER_REGISTRATION, CommandSpec, RoleSpec

__all__ = ["GRAPH_QUEUE_SIZE", "REGISTER_EVAL", "REGISTER_VERB", "REGISTRATION_ROLE"]

#: Frames the node's worker queue holds in the graph: registration takes ~1-3 s a frame on 2 cores, so in a
#: replay the ready frames pile up; 256 holds a 17 s walk (the runner waits until the queue is empty).
GRAPH_QUEUE_SIZE = 256

#: Role ``registration``: the femur pose refined against each image (/register/pose, /register/overlay).
REGISTRATION_ROLE = RoleSpec(
    node="fluo_register.nodes.registration_node:RegistrationNode",
    order=ORDER_REGISTRATION,
    help="2D-3D registration of the bone model to each image (/register/pose, /register/overlay)",
    # the search's own defaults (RegisterConfig): the graph registers as `fluo eval register` measured
    params={"queue_size": GRAPH_QUEUE_SIZE},
    frame_topics=("/init/pose", "/register/pose"),
    fast_backlog=2,  # --fast: seconds per frame; the replay holds back once two frames wait here (issue 15)
)

#: ``fluo register IMAGE --bone MODEL --camera CAM --start POSE.json``.
REGISTER_VERB = CommandSpec("fluo_register.cli", "register a bone model to one radiograph (pose JSON, overlay)")

#: ``fluo eval register SESSION``.
REGISTER_EVAL = CommandSpec("fluo_register.evaluate", "2D-3D registration vs truth (thesis 3.2.3, Fig. 3.6/3.7)")
