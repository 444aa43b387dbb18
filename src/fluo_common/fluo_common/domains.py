"""The ROS domains the project picks for its own graphs (pure: no ROS import, usable by any module).

``fluo demo`` and the tests run self-contained graphs; on the default domain 0 they would meet any other graph
of the host (a lab's live one, another ``make run``, a test) and their topics would mix (one demo run beside a
test counted 270 images of a 90-frame session). Each picks a domain of its own range from its process id.
"""

from __future__ import annotations

import os

__all__ = ["DEMO_DOMAINS", "TEST_DOMAINS", "pick_domain_id"]

#: ROS domains ``fluo demo`` picks its graph's from (when ``ROS_DOMAIN_ID`` is not set).
DEMO_DOMAINS = range(1, 51)
#: ROS domains the tests pick theirs from: apart from the demo's, so ``make run`` beside ``make test`` (or CI)
#: never mixes graphs. ROS 2 documents 0-101 as safe on Linux; the higher ones work where no ephemeral port
#: collides (they have on these machines).
TEST_DOMAINS = range(51, 201)


def pick_domain_id(domains: range, salt: int = 0) -> int:
    """A domain of ``domains`` from this process's id (and ``salt``, for several per process).

    Parameters
    ----------
    domains : range
        :data:`DEMO_DOMAINS` or :data:`TEST_DOMAINS`.
    salt : int
        Varies the pick within one process.

    Returns
    -------
    int
    """
    return domains[(os.getpid() * 7 + salt) % len(domains)]
