"""Shared helpers of the graph tests: phantom sessions and one call of `fluo run`."""

from __future__ import annotations

import json
from pathlib import Path

from fluo_common.domains import TEST_DOMAINS, pick_domain_id

#: ``fluo run`` flags for a graph test that needs the registration node to run but not to be accurate: one fine
#: pass at half scale, no restarts, the small probe grid (the supervision tests' 4 s walk: 13-17 s instead of 30 s of
#: ``--processes``).
LIGHT_REGISTRATION = ("--param", "registration.fine_restarts=0", "--param", "registration.fine_scale=0.5",
                      "--param", "registration.max_evals_stage=100", "--param", "registration.probe_levels=1")


def phantom(out: Path, **kw) -> Path:
    from fluo_mocap_bringup.phantom.config import PhantomConfig
    from fluo_mocap_bringup.phantom.generator import generate

    cfg = dict(kind="walk", difficulty="easy", seconds=2.0, scale=0.125, progress=False)
    cfg.update(kw)
    generate(PhantomConfig(**cfg), out)
    return out


BENCH = Path(__file__).resolve().parents[1] / "runs" / "bench"


def cached_phantom(name: str, **kw) -> Path:
    """A phantom session generated once into ``runs/bench/sessions/<name>`` and reused (a 4 s walk at
    full resolution takes minutes to render). Written to a sibling folder and renamed when complete,
    so an interrupted generation is never reused; a different configuration needs a different name."""
    import shutil

    out = BENCH / "sessions" / name
    if (out / "session.yaml").is_file() and (out / "truth").is_dir():
        return out
    part = out.with_name(name + ".partial")
    shutil.rmtree(part, ignore_errors=True)
    part.parent.mkdir(parents=True, exist_ok=True)
    phantom(part, **kw)
    shutil.rmtree(out, ignore_errors=True)
    part.rename(out)
    return out


_NEXT = [0]


def domain_id() -> int:
    """A ROS domain per call, derived from the pid, so parallel runs do not talk to each other."""
    _NEXT[0] += 1
    return pick_domain_id(TEST_DOMAINS, _NEXT[0])


def run(session: Path, tmp: Path, *extra: str) -> dict:
    from fluo_mocap_bringup.ros.runner import main

    out = tmp / f"summary_{_NEXT[0]}.json"
    rc = main([str(session), "--quiet", "--domain-id", str(domain_id()), "--summary-json", str(out),
               "--timeout", "120", *extra])
    assert rc == 0
    return json.loads(out.read_text())


def truth_pairs(session: Path) -> tuple[dict[int, int], list[int]]:
    from fluo_common.truth import load_truth

    t = load_truth(session)
    pairs = {int(i): int(j) for i, j in zip(t.frame_indices, t.pulse_for_frame, strict=True) if j >= 0}
    unpaired = [int(i) for i, j in zip(t.frame_indices, t.pulse_for_frame, strict=True) if j < 0]
    return pairs, unpaired
