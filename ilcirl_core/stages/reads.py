"""What each stage reads: the top-level config fields whose values key its artifact.

Kept apart from the stage functions, so that keying a stage (the plan, ``ilcirl status``,
the store) imports no solver and no torch. Each stage module repeats its entry as
``READS``.
"""

from __future__ import annotations

_ONLINE: tuple[str, ...] = ("plant", "time", "rto", "disturbance", "ilc", "ppo", "online")

#: top-level config fields each stage reads (and whose values key its artifact)
STAGE_READS: dict[str, tuple[str, ...]] = {
    "rto": ("plant", "time", "rto"),
    "ltv": ("plant", "time", "rto", "ltv"),
    "ilc_study": ("plant", "time", "rto", "disturbance", "ilc", "seed"),
    "pretrain": ("plant", "time", "rto", "disturbance", "ilc", "ppo", "pretrain", "seed"),
    "online": _ONLINE,
    "baseline": _ONLINE,
    "compare": (),
    "exploration": (*_ONLINE, "exploration"),
}
